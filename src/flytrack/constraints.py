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

from .model import FlyModel, normalize_state, rotation_matrices, split_state

__all__ = ["project", "roll_symmetry", "roll_asymmetry"]


def _transverse_angles(p: np.ndarray):
    """Angles in the body's transverse (y, z) plane of the two wing vectors (A1-A2)."""
    _, _, qlw, qrw = split_state(p)
    RL = rotation_matrices(qlw)  # wing -> body
    RR = rotation_matrices(qrw)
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
    d = (aL + aR - np.pi) / 2.0
    return (d + np.pi / 2) % np.pi - np.pi / 2


def _kabsch(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Rotations (S, 3, 3) minimising sum |dst - R src|^2 about the origin (no translation)."""
    H = np.einsum("spi,spj->sij", src, dst)
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(np.einsum("sij,sjk->sik", U, Vt)))
    D = np.zeros_like(H)
    D[:, 0, 0] = 1.0
    D[:, 1, 1] = 1.0
    D[:, 2, 2] = d
    return np.einsum("sji,sjk,slk->sil", Vt, D, U)


def roll_symmetry(p, model: FlyModel, *, min_projection: float = 0.2) -> np.ndarray:
    """Constraint ``w2``: roll the body to wing symmetry and keep the wings in place (A4-A6).

    Where a wing lies almost along the body axis (its transverse projection shorter than
    ``min_projection``) the symmetry says nothing and the state is left as it is.
    """
    p = np.asarray(p, dtype=float)
    single = p.ndim == 1
    P = np.atleast_2d(p).copy()
    rho = roll_asymmetry(P)
    _, _, strength = _transverse_angles(P)
    rho = np.where(strength >= min_projection, rho, 0.0)
    T, qb, qlw, qrw = split_state(P)
    Rb = rotation_matrices(qb)
    # A4-A5: rotate about the body's own x axis through T: Rb' = Rb Rx(rho), T unchanged
    Rx = Rotation.from_rotvec(np.outer(rho, [1.0, 0.0, 0.0])).as_matrix()
    Rb_new = np.einsum("sij,sjk->sik", Rb, Rx)
    out = P.copy()
    out[:, 3:7] = Rotation.from_matrix(Rb_new).as_quat()
    # A6: wing joints that keep each wing's points where they were, body fixed
    for side, sl in (("left_wing", slice(7, 11)), ("right_wing", slice(11, 15))):
        X = model.parts[side].points  # (K, 3) wing frame
        Rw = rotation_matrices(P[:, sl])
        hinge = model.hinges[side]
        world_old = np.einsum("sij,sjk,pk->spi", Rb, Rw, X) + np.einsum("sij,j->si", Rb,
                                                                         hinge)[:, None]
        # targets in the new body frame, about the hinge: Rb'^T (X* - T) - T_bw
        target = np.einsum("sji,spj->spi", Rb_new, world_old) - hinge
        Rw_new = _kabsch(np.broadcast_to(X, target.shape), target)
        out[:, sl] = Rotation.from_matrix(Rw_new).as_quat()
    out = normalize_state(out)
    return out[0] if single else out


def project(p, model: FlyModel, *, roll: bool = True) -> np.ndarray:
    """The complete projection ``w = w2(w1(p))`` (``roll=False``: w1 only)."""
    q = normalize_state(p)
    return roll_symmetry(q, model) if roll else q
