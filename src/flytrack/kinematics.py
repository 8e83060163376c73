"""Kinematic angles of body and wings, exactly as DESIGN.md defines them.

Body: yaw, pitch, roll are the intrinsic Z-Y-X Euler angles of the body frame relative to
a level frame (x horizontal along the world x, z along gravity); positive pitch is nose up.

Wings, in the stroke plane frame of the paper's Fig. 13 (body coordinates, ``b`` = 62 deg):
``x_s = (cos b, 0, sin b)``, ``z_s = (-sin b, 0, cos b)``. For the hinge-to-tip unit vector
``u``: stroke position ``theta = atan2(u.x_s, |u.y|)`` (forward positive), deviation
``phi = asin(-u.z_s)`` (dorsal positive), and the geometric angle of attack ``alpha`` is the
angle, 0..180 deg, between the chord (trailing -> leading edge) and the wing's direction of
motion relative to the body, both projected on the plane normal to the span.

The inverse (:func:`wing_quaternion`) builds a wing rotation from ``(theta, phi, psi)``,
``psi`` being the wing's rotation about its span: the chord is ``cos(psi) e1 + sin(psi) e3``
with ``e1`` the direction of increasing stroke position and ``e3`` the dorsal normal of the
stroke surface. A wing moving forward (downstroke) at ``psi`` has ``alpha = psi``; moving
backward, ``alpha = 180 deg - psi``.
"""

from __future__ import annotations

import warnings

import numpy as np
from scipy.spatial.transform import Rotation

from .errors import InputError
from .model import WING_SIDES, rotation_matrices, split_state

__all__ = [
    "KINEMATICS_COLUMNS",
    "STROKE_PLANE_DEG",
    "angle_of_attack",
    "body_angles",
    "body_quaternion",
    "level_frame",
    "pose_kinematics",
    "stroke_plane_axes",
    "wing_angles",
    "wing_quaternion",
    "wing_vectors",
]

STROKE_PLANE_DEG = 62.0

KINEMATICS_COLUMNS = (
    "frame", "time_s", "x", "y", "z", "body_roll_deg", "body_pitch_deg", "body_yaw_deg",
    "left_stroke_deg", "left_deviation_deg", "left_aoa_deg",
    "right_stroke_deg", "right_deviation_deg", "right_aoa_deg",
)


def _side_sign(side: str) -> float:
    try:
        return WING_SIDES[side]
    except KeyError:
        raise InputError(f"Expected side 'left_wing' or 'right_wing', got {side!r}") from None


def stroke_plane_axes(beta: float = np.deg2rad(STROKE_PLANE_DEG)) -> np.ndarray:
    """Rows ``x_s, y_s, z_s`` of the stroke plane frame in body coordinates (3, 3)."""
    c, s = np.cos(beta), np.sin(beta)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def level_frame(up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """Columns x (horizontal, along world x), y, z (along gravity) of the level frame (3, 3).

    When ``up`` is along the world x, the world y takes the place of the world x.
    """
    up = np.asarray(up, dtype=float)
    if up.shape != (3,) or not np.linalg.norm(up) > 0:
        raise InputError(f"Expected 'up' a non-zero 3-vector, got {up.tolist()}")
    down = -up / np.linalg.norm(up)
    ref = np.array([1.0, 0.0, 0.0])
    if abs(ref @ down) > 0.99:
        ref = np.array([0.0, 1.0, 0.0])
    x = ref - (ref @ down) * down
    x /= np.linalg.norm(x)
    y = np.cross(down, x)
    return np.column_stack([x, y, down])


def body_angles(qb, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """Yaw, pitch, roll (..., 3) in radians of body quaternions (..., 4)."""
    qb = np.asarray(qb, dtype=float)
    L = level_frame(up)
    R = L.T @ rotation_matrices(qb)
    with warnings.catch_warnings():  # at pitch +-90 deg yaw and roll share one angle
        warnings.simplefilter("ignore", UserWarning)
        e = Rotation.from_matrix(R.reshape(-1, 3, 3)).as_euler("ZYX")
    return e.reshape(qb.shape[:-1] + (3,))


def body_quaternion(yaw, pitch, roll, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """Body quaternions (..., 4) of yaw, pitch, roll (radians, intrinsic Z-Y-X)."""
    yaw, pitch, roll = np.broadcast_arrays(*(np.asarray(a, float) for a in (yaw, pitch, roll)))
    e = np.stack([yaw, pitch, roll], axis=-1)
    R = level_frame(up) @ Rotation.from_euler("ZYX", e.reshape(-1, 3)).as_matrix()
    return Rotation.from_matrix(R).as_quat().reshape(e.shape[:-1] + (4,))


def wing_vectors(qw, side: str) -> tuple[np.ndarray, np.ndarray]:
    """Body-frame span (hinge -> tip) and chord (trailing -> leading) unit vectors (..., 3)."""
    sign = _side_sign(side)
    Rw = rotation_matrices(qw)
    return sign * Rw[..., :, 1], Rw[..., :, 0]


def _stroke_basis(theta, sign: float, axes: np.ndarray):
    """``e1 = d u / d theta`` direction (unit) in body coordinates for stroke position theta."""
    x_s, y_s, _ = axes
    return np.cos(theta)[..., None] * x_s - (sign * np.sin(theta))[..., None] * y_s


def wing_angles(qw, side: str, beta: float = np.deg2rad(STROKE_PLANE_DEG)) -> np.ndarray:
    """Stroke position, deviation and wing rotation ``(theta, phi, psi)`` (..., 3), radians."""
    sign = _side_sign(side)
    axes = stroke_plane_axes(beta)
    u, c = wing_vectors(qw, side)
    theta = np.arctan2(u @ axes[0], np.abs(u @ axes[1]))
    phi = np.arcsin(np.clip(-(u @ axes[2]), -1.0, 1.0))
    e1 = _stroke_basis(theta, sign, axes)
    e3 = sign * np.cross(u, e1)
    e3 /= np.linalg.norm(e3, axis=-1, keepdims=True)
    psi = np.arctan2(np.sum(c * e3, -1), np.sum(c * e1, -1))
    return np.stack([theta, phi, psi], axis=-1)


def wing_quaternion(theta, phi, psi, side: str,
                    beta: float = np.deg2rad(STROKE_PLANE_DEG)) -> np.ndarray:
    """Wing -> body quaternions (..., 4) from stroke position, deviation and rotation (rad).

    The inverse of :func:`wing_angles` for ``|theta| < 90 deg`` and ``|phi| < 90 deg``.
    """
    sign = _side_sign(side)
    theta, phi, psi = np.broadcast_arrays(*(np.asarray(a, float) for a in (theta, phi, psi)))
    axes = stroke_plane_axes(beta)
    x_s, y_s, z_s = axes
    cp = np.cos(phi)[..., None]
    u = (cp * np.sin(theta)[..., None] * x_s + cp * np.cos(theta)[..., None] * sign * y_s
         - np.sin(phi)[..., None] * z_s)
    e1 = _stroke_basis(theta, sign, axes)
    e3 = sign * np.cross(u, e1)
    c = np.cos(psi)[..., None] * e1 + np.sin(psi)[..., None] * e3
    ywing = sign * u  # the wing frame's +y axis in body coordinates
    R = np.stack([c, ywing, np.cross(c, ywing)], axis=-1)
    return Rotation.from_matrix(R.reshape(-1, 3, 3)).as_quat().reshape(theta.shape + (4,))


def angle_of_attack(qw, side: str, *, min_speed: float = 1e-6) -> np.ndarray:
    """Geometric angle of attack (N,) in radians of a sequence of wing quaternions (N, 4).

    The direction of motion is the time derivative of the span vector (central
    differences, one-sided at the ends); NaN where the wing does not move (< ``min_speed``
    radians a frame) or where a frame is missing (NaN).
    """
    qw = np.asarray(qw, dtype=float)
    if qw.ndim != 2 or qw.shape[1] != 4:
        raise InputError(f"Expected wing quaternions with shape (N, 4), got {qw.shape}")
    n = len(qw)
    if n < 2:
        return np.full(n, np.nan)
    ok = np.all(np.isfinite(qw), axis=1)
    u = np.full((n, 3), np.nan)
    c = np.full((n, 3), np.nan)
    if ok.any():
        u[ok], c[ok] = wing_vectors(qw[ok], side)
    v = np.gradient(u, axis=0, edge_order=2 if n >= 3 else 1)
    v -= np.sum(v * u, -1, keepdims=True) * u
    c = c - np.sum(c * u, -1, keepdims=True) * u
    speed = np.linalg.norm(v, axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        cosang = np.sum(c * v, -1) / (np.linalg.norm(c, axis=-1) * speed)
        alpha = np.arccos(np.clip(cosang, -1.0, 1.0))
    alpha[~(speed > min_speed)] = np.nan
    return alpha


def pose_kinematics(poses, fps: float, *, first_frame: int = 0, up=(0.0, 0.0, 1.0),
                    beta: float = np.deg2rad(STROKE_PLANE_DEG)) -> dict[str, np.ndarray]:
    """The kinematics.csv columns (DESIGN.md) of a sequence of poses (N, 15), unsmoothed.

    Angles are in degrees (the file's units), positions in mm. NaN rows stay NaN.
    """
    poses = np.asarray(poses, dtype=float)
    if poses.ndim != 2 or poses.shape[1] != 15:
        raise InputError(f"Expected poses with shape (N, 15), got {poses.shape}")
    if not fps > 0:
        raise InputError(f"Expected a positive frame rate, got {fps!r}")
    n = len(poses)
    T, qb, qlw, qrw = split_state(poses)
    ok = np.all(np.isfinite(poses), axis=1)
    out: dict[str, np.ndarray] = {
        "frame": np.arange(first_frame, first_frame + n),
        "time_s": np.arange(first_frame, first_frame + n) / fps,
        "x": T[:, 0], "y": T[:, 1], "z": T[:, 2],
    }
    ypr = np.full((n, 3), np.nan)
    if ok.any():
        ypr[ok] = body_angles(qb[ok], up)
    out["body_roll_deg"] = np.rad2deg(ypr[:, 2])
    out["body_pitch_deg"] = np.rad2deg(ypr[:, 1])
    out["body_yaw_deg"] = np.rad2deg(ypr[:, 0])
    for prefix, side, q in (("left", "left_wing", qlw), ("right", "right_wing", qrw)):
        ang = np.full((n, 3), np.nan)
        if ok.any():
            ang[ok] = wing_angles(q[ok], side, beta)
        out[f"{prefix}_stroke_deg"] = np.rad2deg(ang[:, 0])
        out[f"{prefix}_deviation_deg"] = np.rad2deg(ang[:, 1])
        out[f"{prefix}_aoa_deg"] = np.rad2deg(angle_of_attack(np.where(ok[:, None], q, np.nan),
                                                              side))
    return out
