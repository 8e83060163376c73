"""The Drosophila constraints as projections onto the constraint surface (Julier & LaViola).

``w1``: every quaternion to unit length (:func:`flytrack.model.normalize_state`).

``w2``: the roll-symmetry constraint of the paper's Appendix (Eqs. A1-A6). The body's roll
about its long axis is practically unobservable from silhouettes; the wings, actuated
together by the thorax, are assumed to sit symmetrically about the body's dorsal-ventral
axis in its transverse plane. ``w2`` rolls the body about its x axis through T (the twist
of Eqs. A4-A5) until the body z axis bisects the two wing vectors projected on the
transverse plane (A1-A3), then re-solves the wing joint rotations so that the wings' points
stay as close as possible to where they were (A6, a Kabsch problem about each hinge).

Both work on one state (15,) or a batch (S, 15) at once (the sigma points).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from .model import FlyModel, align_state, normalize_state, rotation_matrices

__all__ = ["project", "roll_symmetry", "roll_asymmetry"]


def _transverse_angles(p: np.ndarray):
    """Angles in the body's transverse (y, z) plane of the two wing vectors (A1-A2)."""
    R = rotation_matrices(np.asarray(p)[..., 7:15].reshape(p.shape[:-1] + (2, 4)))
    RL, RR = R[..., 0, :, :], R[..., 1, :, :]  # wing -> body
    vL = RL[..., :, 1]  # V_L = Y^lw, tip -> hinge, in body coordinates
    vR = -RR[..., :, 1]  # V_R = -Y^rw
    aL = np.arctan2(vL[..., 2], vL[..., 1])
    aR = np.arctan2(vR[..., 2], vR[..., 1])
    sL = np.hypot(vL[..., 1], vL[..., 2])
    sR = np.hypot(vR[..., 1], vR[..., 2])
    return aL, aR, np.minimum(sL, sR)


def roll_asymmetry(p) -> np.ndarray:
    """The roll (rad) that would make the wings symmetric about the body z axis (A3).

    Mirror symmetry about the z axis of the transverse plane maps the angle a to pi - a,
    so the wings are symmetric when ``aL + aR = pi`` (mod 2 pi). A roll of the body by
    ``rho`` about x turns both body-frame angles by ``-rho``; the smallest such roll is
    returned, in (-pi/2, pi/2].
    """
    aL, aR, _ = _transverse_angles(np.asarray(p, float))
    return _roll_from_angles(aL, aR)


def _roll_from_angles(aL, aR):
    d = (aL + aR - np.pi) / 2.0
    return (d + np.pi / 2) % np.pi - np.pi / 2


def _kabsch(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Rotations (S, 3, 3) minimising sum |dst - R src|^2 about the origin (no translation)."""
    H = np.swapaxes(src, 1, 2) @ dst  # sum_p src_p dst_p^T, (S, 3, 3)
    U, _, Vt = np.linalg.svd(H)
    V = np.swapaxes(Vt, 1, 2)
    Ut = np.swapaxes(U, 1, 2)
    d = np.sign(np.linalg.det(V @ Ut))
    V[:, :, 2] *= d[:, None]  # V diag(1, 1, d): a proper rotation
    return V @ Ut


def roll_symmetry(p, model: FlyModel, *, min_projection: float = 0.2,
                  passes: int = 2, max_roll: float | None = None) -> np.ndarray:
    """Constraint ``w2``: roll the body to wing symmetry and keep the wings in place (A4-A6).

    Rolling the body moves the hinges, so the wings re-solved by A6 are a little off the
    symmetry again; ``passes`` repeats the step (each leaves about a quarter of the
    asymmetry). Where a wing lies almost along the body axis (its transverse projection
    shorter than ``min_projection``) the symmetry says nothing and the state is left as is.
    ``max_roll`` (rad), when given, bounds the roll applied by each pass: a departure from
    the paper, so that one frame's wrong wing fit cannot turn the body over (the symmetry
    is then reached over a few frames).
    """
    p = np.asarray(p, dtype=float)
    single = p.ndim == 1
    P = np.atleast_2d(p).copy()
    for _ in range(passes):
        P = _roll_step(P, model, min_projection, max_roll)
    return P[0] if single else P


def _roll_step(P: np.ndarray, model: FlyModel, min_projection: float,
               max_roll: float | None = None) -> np.ndarray:
    aL, aR, strength = _transverse_angles(P)
    rho = _roll_from_angles(aL, aR)
    rho = np.where(strength >= min_projection, rho, 0.0)
    if max_roll is not None:
        rho = np.clip(rho, -max_roll, max_roll)
    Rall = rotation_matrices(P[:, 3:].reshape(-1, 3, 4))  # body, left, right: one call
    Rb = Rall[:, 0]
    # A4-A5: rotate about the body's own x axis through T: Rb' = Rb Rx(rho), T unchanged
    Rx = Rotation.from_rotvec(np.outer(rho, [1.0, 0.0, 0.0])).as_matrix()
    Rb_new = Rb @ Rx
    out = P.copy()
    new_R = [Rb_new]
    # A6: wing joints that keep each wing's points where they were, body fixed
    for i, (side, _sl) in enumerate((("left_wing", slice(7, 11)), ("right_wing", slice(11, 15))),
                                   start=1):
        X = model.parts[side].points[::8]  # a dozen outline points fix a rotation
        Rw = Rall[:, i]
        hinge = model.hinges[side]
        # the wing's points relative to T, in the world: Rb (Rw X + T_bw)
        world_old = (X @ np.swapaxes(Rw, 1, 2) + hinge) @ np.swapaxes(Rb, 1, 2)
        # targets in the new body frame, about the hinge: Rb'^T (X* - T) - T_bw
        target = world_old @ Rb_new - hinge
        new_R.append(_kabsch(np.broadcast_to(X, target.shape), target))
    quats = Rotation.from_matrix(np.concatenate(new_R)).as_quat().reshape(3, -1, 4)
    out[:, 3:7], out[:, 7:11], out[:, 11:15] = quats
    return align_state(normalize_state(out), P)


def project(p, model: FlyModel, *, roll: bool = True, passes: int = 2,
            max_roll: float | None = None, min_projection: float = 0.2) -> np.ndarray:
    """The complete projection ``w = w2(w1(p))`` (``roll=False``: w1 only)."""
    q = normalize_state(p)
    if not roll:
        return q
    return roll_symmetry(q, model, passes=passes, max_roll=max_roll,
                         min_projection=min_projection)
