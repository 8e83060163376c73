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

from .kernels import roll_symmetry_passes
from .model import FlyModel, check_state, normalize_state, rotation_matrices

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
    return _roll_passes(p, model, passes, 1, min_projection, max_roll)


def _wing_moments(model: FlyModel) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per wing (left, right): the hinge T_bw (2, 3), ``C = sum_p X_p X_p^T`` (2, 3, 3) and
    ``s = sum_p X_p`` (2, 3) of a dozen outline points X_p (wing frame): all A6 needs of
    the points (made once per model)."""

    def make():
        hinges, moments, sums = [], [], []
        for side in ("left_wing", "right_wing"):
            X = model.parts[side].points[::8]  # a dozen outline points fix a rotation
            hinges.append(np.asarray(model.hinges[side], float))
            moments.append(X.T @ X)
            sums.append(X.sum(axis=0))
        return np.array(hinges), np.array(moments), np.array(sums)

    return model.derived("roll moments", make)


def _roll_step(P: np.ndarray, model: FlyModel, min_projection: float,
               max_roll: float | None = None) -> np.ndarray:
    """One pass of w2 on states (S, 15) with unit quaternions. A4-A5 turn the body by
    ``qb' = qb qx(rho)``; A6 is solved without the points: in the new body frame a wing
    point X (wing frame, about its hinge) is wanted at ``Y = A X + t``, ``A = Rx^T Rw``,
    ``t = Rx^T T_bw - T_bw``, and the best rotation about the hinge (Horn's quaternion)
    needs only ``sum X Y^T = C A^T + s t^T``. Compiled (flytrack.kernels)."""
    return _roll_passes(P, model, 1, 0, min_projection, max_roll)


def _roll_passes(p, model: FlyModel, passes: int, normalize: int, min_projection: float,
                 max_roll: float | None) -> np.ndarray:
    """``passes`` passes of w2 on a state or states, their quaternions first put to unit
    length ``normalize`` times (w1), in one compiled call."""
    p = check_state(p)
    hinges, moments, sums = _wing_moments(model)
    bound = -1.0 if max_roll is None else float(max_roll)
    out = roll_symmetry_passes(np.ascontiguousarray(np.atleast_2d(p)), hinges, moments, sums,
                               float(min_projection), bound, int(passes), int(normalize))
    return out[0] if p.ndim == 1 else out


def project(p, model: FlyModel, *, roll: bool = True, passes: int = 2,
            max_roll: float | None = None, min_projection: float = 0.2) -> np.ndarray:
    """The complete projection ``w = w2(w1(p))`` (``roll=False``: w1 only)."""
    if not roll:
        return normalize_state(p)
    # w1 twice, as w1 then w2 (which begins with w1) do it
    return _roll_passes(p, model, passes, 2, min_projection, max_roll)
