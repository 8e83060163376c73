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
from scipy import signal
from scipy.spatial.transform import Rotation

from .errors import InputError
from .model import WING_SIDES, rotation_matrices, split_state

__all__ = [
    "KINEMATICS_COLUMNS",
    "STROKE_PLANE_DEG",
    "angle_of_attack",
    "body_angles",
    "body_quaternion",
    "finite_runs",
    "landmark_kinematics",
    "level_frame",
    "pose_kinematics",
    "smooth_poses",
    "smooth_series",
    "stroke_plane_axes",
    "wing_angles",
    "wing_quaternion",
    "wing_vectors",
    "wing_span_vectors",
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
    u = wing_span_vectors(theta, phi, side, beta)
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


def wing_span_vectors(theta, phi, side: str,
                      beta: float = np.deg2rad(STROKE_PLANE_DEG)) -> np.ndarray:
    """Body-frame hinge -> tip unit vectors (..., 3) of stroke position and deviation (rad)."""
    sign = _side_sign(side)
    x_s, y_s, z_s = stroke_plane_axes(beta)
    theta, phi = np.broadcast_arrays(np.asarray(theta, float), np.asarray(phi, float))
    cp = np.cos(phi)[..., None]
    return (cp * np.sin(theta)[..., None] * x_s + cp * np.cos(theta)[..., None] * sign * y_s
            - np.sin(phi)[..., None] * z_s)


def finite_runs(ok: np.ndarray) -> list[tuple[int, int]]:
    """(start, stop) of the runs of True in a boolean vector."""
    d = np.diff(np.concatenate([[0], ok.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1), strict=True))


def smooth_series(x, fps: float, cutoff_hz: float, *, order: int = 4, what: str = "series"
                  ) -> np.ndarray:
    """Zero-phase Butterworth low-pass of ``x`` (N, ...) along axis 0, run by run.

    ``order`` is the order of the filter run forward and backward (``sosfiltfilt``: the
    magnitude response is squared, the phase is zero). Rows with a NaN are gaps: each run of
    finite rows is filtered on its own and the gaps stay NaN. A run too short for the filter
    is left as it is (with a warning), and so is everything when the cut-off is not below
    the Nyquist frequency.
    """
    x = np.array(x, dtype=float, copy=True)
    if not fps > 0:
        raise InputError(f"Expected a positive frame rate, got {fps!r}")
    if not cutoff_hz > 0:
        raise InputError(f"Expected a positive cut-off frequency for the {what}, got "
                         f"{cutoff_hz!r}")
    nyquist = 0.5 * fps
    if cutoff_hz >= nyquist:
        warnings.warn(f"{what}: cut-off {cutoff_hz:g} Hz is not below the Nyquist frequency "
                      f"{nyquist:g} Hz of {fps:g} frames/s; not smoothed", stacklevel=2)
        return x
    sos = signal.butter(order, cutoff_hz / nyquist, output="sos")
    padlen = 3 * (2 * len(sos) + 1)
    flat = x.reshape(len(x), -1)
    ok = np.all(np.isfinite(flat), axis=1)
    short = 0
    for a, b in finite_runs(ok):
        if b - a <= padlen:
            short += 1
            continue
        flat[a:b] = signal.sosfiltfilt(sos, flat[a:b], axis=0)
    if short:
        warnings.warn(f"{what}: {short} run{'s' if short > 1 else ''} of frames between gaps "
                      f"shorter than {padlen + 1} frames left unsmoothed", stacklevel=2)
    return flat.reshape(x.shape)


def _continuous_quaternions(q: np.ndarray) -> np.ndarray:
    """Quaternions (N, 4) with signs chosen so that neighbours lie in one hemisphere.

    q and -q are one rotation: filtering the components across a sign flip would make a
    spike, so each quaternion is flipped to agree with the last finite one before it.
    """
    q = np.array(q, dtype=float, copy=True)
    ok = np.all(np.isfinite(q), axis=1)
    idx = np.flatnonzero(ok)
    if len(idx) < 2:
        return q
    d = np.sum(q[idx[1:]] * q[idx[:-1]], axis=1)
    flips = np.concatenate([[1.0], np.cumprod(np.where(d < 0, -1.0, 1.0))])
    q[idx] *= flips[:, None]
    return q


def _unwrap_runs(a: np.ndarray) -> np.ndarray:
    """``np.unwrap`` along axis 0 within each run of finite rows (NaN rows are gaps)."""
    a = np.array(a, dtype=float, copy=True)
    ok = np.all(np.isfinite(a.reshape(len(a), -1)), axis=1)
    for i, j in finite_runs(ok):
        a[i:j] = np.unwrap(a[i:j], axis=0)
    return a


def smooth_poses(poses, fps: float, *, wing_cutoff_hz: float = 1000.0,
                 body_cutoff_hz: float = 250.0, order: int = 4,
                 beta: float = np.deg2rad(STROKE_PLANE_DEG)) -> np.ndarray:
    """Poses (N, 15) low-passed with a zero-phase Butterworth filter (DESIGN.md state).

    Position and body orientation use ``body_cutoff_hz``, the wings ``wing_cutoff_hz``.
    Orientations are filtered in representations without jumps: the body as a
    sign-continuous quaternion (renormalised), which has no wrap at +-180 deg and no
    gimbal lock; each wing as its unwrapped stroke position, deviation and rotation about
    the span, which a wingbeat moves almost sinusoidally (filtering the wing's quaternion
    components instead would distort the stroke: they are not linear in the angles). NaN
    rows (lost frames) stay NaN.
    """
    poses = np.asarray(poses, dtype=float)
    if poses.ndim != 2 or poses.shape[1] != 15:
        raise InputError(f"Expected poses with shape (N, 15), got {poses.shape}")
    out = np.full_like(poses, np.nan)
    ok = np.all(np.isfinite(poses), axis=1)
    src = np.where(ok[:, None], poses, np.nan)
    out[:, :3] = smooth_series(src[:, :3], fps, body_cutoff_hz, order=order,
                               what="body position")
    q = smooth_series(_continuous_quaternions(src[:, 3:7]), fps, body_cutoff_hz, order=order,
                      what="body orientation")
    out[:, 3:7] = q / np.linalg.norm(q, axis=1, keepdims=True)
    for sl, side in ((slice(7, 11), "left_wing"), (slice(11, 15), "right_wing")):
        ang = np.full((len(poses), 3), np.nan)
        if ok.any():
            ang[ok] = wing_angles(src[ok, sl], side, beta)
        ang = smooth_series(_unwrap_runs(ang), fps, wing_cutoff_hz, order=order,
                            what=side.replace("_", " "))
        good = np.all(np.isfinite(ang), axis=1)
        if good.any():
            out[good, sl] = wing_quaternion(ang[good, 0], ang[good, 1], ang[good, 2], side,
                                            beta)
    return out


def landmark_kinematics(points: dict, fps: float, *, first_frame: int = 0,
                        up=(0.0, 0.0, 1.0), beta: float = np.deg2rad(STROKE_PLANE_DEG)
                        ) -> dict[str, np.ndarray]:
    """kinematics.csv columns from the six landmarks (name -> (N, 3) world points).

    What a manual digitizer measures: the body frame from head, tail and hinges (x from
    tail to head, y towards the right hinge), position = the head-tail midpoint, each
    wing's span from hinge to tip. Points give no rotation about the span: the angle of
    attack is NaN. Frames with a missing point are NaN.
    """
    try:
        P = {k: np.asarray(points[k], dtype=float) for k in (
            "head", "tail", "left_hinge", "left_tip", "right_hinge", "right_tip")}
    except KeyError as exc:
        raise InputError(f"Expected the six landmarks, missing {exc.args[0]!r}") from None
    n = len(P["head"])
    x = P["head"] - P["tail"]
    with np.errstate(invalid="ignore", divide="ignore"):
        x /= np.linalg.norm(x, axis=1, keepdims=True)
        lr = P["right_hinge"] - P["left_hinge"]
        y = lr - np.sum(lr * x, axis=1, keepdims=True) * x
        y /= np.linalg.norm(y, axis=1, keepdims=True)
    z = np.cross(x, y)
    Rb = np.stack([x, y, z], axis=-1)
    ok = np.all(np.isfinite(Rb.reshape(n, 9)), axis=1)
    for k in P:
        ok &= np.all(np.isfinite(P[k]), axis=1)
    frames = np.arange(first_frame, first_frame + n)
    mid = 0.5 * (P["head"] + P["tail"])
    out: dict[str, np.ndarray] = {"frame": frames, "time_s": frames / fps,
                                  "x": mid[:, 0], "y": mid[:, 1], "z": mid[:, 2]}
    ypr = np.full((n, 3), np.nan)
    if ok.any():
        q = Rotation.from_matrix(Rb[ok]).as_quat()
        ypr[ok] = body_angles(q, up)
    out["body_roll_deg"] = np.rad2deg(ypr[:, 2])
    out["body_pitch_deg"] = np.rad2deg(ypr[:, 1])
    out["body_yaw_deg"] = np.rad2deg(ypr[:, 0])
    axes = stroke_plane_axes(beta)
    for side in ("left", "right"):
        span = P[f"{side}_tip"] - P[f"{side}_hinge"]
        with np.errstate(invalid="ignore", divide="ignore"):
            u = np.einsum("nji,nj->ni", Rb, span)
            u /= np.linalg.norm(u, axis=1, keepdims=True)
        theta = np.arctan2(u @ axes[0], np.abs(u @ axes[1]))
        phi = np.arcsin(np.clip(-(u @ axes[2]), -1.0, 1.0))
        out[f"{side}_stroke_deg"] = np.where(ok, np.rad2deg(theta), np.nan)
        out[f"{side}_deviation_deg"] = np.where(ok, np.rad2deg(phi), np.nan)
        out[f"{side}_aoa_deg"] = np.full(n, np.nan)
    return out
