"""The flies the generator draws: the tracker's own model, or a fly that is not the model.

A tracker scored on images of its own model commits an inverse crime: the silhouettes it
fits are exactly those it can produce. :class:`UnlikeFly` is drawn at random per seed from
a family of shapes the tracker does not have:

- a body of three separate parts, each its own solid of revolution with elliptical
  cross-sections: an ellipsoidal head, an ellipsoidal thorax that humps dorsally, and an
  egg-shaped abdomen that may droop, with a waist where thorax and abdomen meet;
- wings with outlines of their own (not the model's B-spline): a rounded tip, a straight
  leading edge close to the span axis, a narrow base with an alula on the trailing edge,
  longitudinal and cross veins darker than the membrane, a darker base;
- hinges a few per cent of the body off the model's place, and body and wings a few per
  cent longer or shorter than the lengths that the clicks (the nominal shape) give;
- six legs of three segments that stand on the pipette before the jump and fold for
  flight after it, wobbling.

:class:`ModelFly` draws the tracker's own model (``--fly model``), for tests that need an
exact match.

Both give, for a pose (or the poses of a shutter's sub-samples), world rings of their
opaque parts, wing outlines, wing veins and dark bases, and leg polylines.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..model import WING_SIDES, FlyModel, FlyShape, rotation_matrices, split_state

__all__ = ["ModelFly", "UnlikeFly", "draw_unlike_fly", "FLIES"]

FLIES = ("unlike", "model")
D2R = math.pi / 180.0

_LEG_HIPS = np.array([[0.40, 0.10, 0.28], [0.22, 0.12, 0.32], [0.02, 0.12, 0.30]])
_LEG_KNEES = np.array([[0.65, 0.45, 0.55], [0.22, 0.55, 0.60], [-0.35, 0.50, 0.55]])
_LEG_FEET = np.array([[0.85, 0.55, 0.95], [0.20, 0.70, 1.05], [-0.60, 0.60, 0.95]])


def _model_legs(shape: FlyShape) -> np.ndarray:
    """Body-frame leg polylines (6, 3, 3) of the model fly: hip, knee, foot, static."""
    s = shape.length / 2.5
    legs = []
    for sign in (-1.0, 1.0):
        m = np.array([1.0, sign, 1.0])
        for i in range(3):
            legs.append(np.stack([_LEG_HIPS[i] * m, _LEG_KNEES[i] * m, _LEG_FEET[i] * m]) * s)
    return np.array(legs)


def _to_world(pose: np.ndarray, points_body: np.ndarray) -> np.ndarray:
    """Body-frame points (P, 3) to the world for poses (..., 15) -> (..., P, 3)."""
    T, qb, _, _ = split_state(pose)
    Rb = rotation_matrices(qb)
    return points_body @ np.swapaxes(Rb, -1, -2) + T[..., None, :]


class ModelFly:
    """The tracker's own model, drawn as the generator always drew it."""

    kind = "model"

    def __init__(self, shape: FlyShape):
        self.model = FlyModel(shape)
        self.shape = shape
        self.legs_body = _model_legs(shape)

    def opaque_rings(self, pose: np.ndarray) -> list[np.ndarray]:
        return [self.model.world_rings(pose, p) for p in ("body", "head")]

    def wing_outlines(self, poses: np.ndarray, side: str) -> np.ndarray:
        """(S, 1, n, 3): the wing's outline ring for each pose."""
        g = self.model.parts[side].rings
        w = self.model.transform(poses, side, g.reshape(-1, 3))
        return w.reshape((len(poses),) + g.shape)

    def wing_details(self, poses: np.ndarray, side: str):
        return None

    def legs(self, pose: np.ndarray, state: float) -> np.ndarray:
        return self.model.transform(pose, "body", self.legs_body.reshape(-1, 3))

    def describe(self) -> dict:
        return {"kind": self.kind}


def _solid(center, axis_angle, half_length, half_width, half_height, profile, n_u=14, n_v=16):
    """Rings (n_u, n_v, 3) of a solid of revolution along an axis in the body's x-z plane,
    pitched by ``axis_angle`` (rad, rear end ventral for positive), with radii scaled by
    ``profile(s)`` for s in [-1 (rear), 1 (front)]."""
    s = -np.cos(np.linspace(0.0, np.pi, n_u))  # dense at the ends
    r = np.sqrt(np.clip(1.0 - s * s, 0.0, None)) * profile(s)
    phi = np.linspace(0.0, 2.0 * np.pi, n_v, endpoint=False)
    local = np.stack([np.broadcast_to((half_length * s)[:, None], (n_u, n_v)),
                      half_width * r[:, None] * np.sin(phi)[None],
                      half_height * r[:, None] * np.cos(phi)[None]], axis=-1)
    c, sn = math.cos(axis_angle), math.sin(axis_angle)
    # rotate about the body y axis so that the rear end (s < 0) goes ventral (+z)
    R = np.array([[c, 0.0, sn], [0.0, 1.0, 0.0], [-sn, 0.0, c]])
    return local @ R.T + np.asarray(center, float)


@dataclass
class UnlikeFly:
    """A fly of other shapes (see the module). Lengths in mm, body frame (x forward, y
    right, z down), origin at the nominal head-tail midpoint."""

    parts_body: dict          # name -> rings (n_u, n_v, 3) in the body frame
    wing_outline: np.ndarray  # (n, 2) right wing (chord x, span y), hinge at 0
    wing_base: np.ndarray     # (m, 2) the darker base region
    wing_veins: list          # polylines (k, 2)
    hinges: dict              # side -> (3,) drawn hinge in the body frame
    leg_hips: np.ndarray      # (6, 3)
    leg_segments: np.ndarray  # (6, 3) segment lengths
    leg_stand: np.ndarray     # (6, 3, 3) unit directions of the segments, standing
    leg_fly: np.ndarray       # (6, 3, 3) folded for flight
    params: dict

    kind = "unlike"

    def opaque_rings(self, pose: np.ndarray) -> list[np.ndarray]:
        return [_to_world(pose, r.reshape(-1, 3)).reshape(r.shape)
                for r in self.parts_body.values()]

    def _wing_world(self, poses: np.ndarray, side: str, pts2: np.ndarray) -> np.ndarray:
        sign = WING_SIDES[side]
        local = np.column_stack([pts2[:, 0], sign * pts2[:, 1], np.zeros(len(pts2))])
        q = split_state(poses)[2 if side == "left_wing" else 3]
        Rw = rotation_matrices(q)
        return _to_world(poses, local @ np.swapaxes(Rw, -1, -2) + self.hinges[side])

    def wing_outlines(self, poses: np.ndarray, side: str) -> np.ndarray:
        w = self._wing_world(poses, side, self.wing_outline)
        return w[:, None]

    def wing_details(self, poses: np.ndarray, side: str):
        """(base outlines (S, 1, m, 3), veins [(S, k, 3)], per-fly appearance)."""
        base = self._wing_world(poses, side, self.wing_base)[:, None]
        veins = [self._wing_world(poses, side, v) for v in self.wing_veins]
        return base, veins

    def legs(self, pose: np.ndarray, state: float) -> np.ndarray:
        g = float(np.clip(state, -0.2, 1.2))
        d = (1.0 - g) * self.leg_stand + g * self.leg_fly
        d /= np.linalg.norm(d, axis=-1, keepdims=True)
        steps = d * self.leg_segments[..., None]
        pts = np.concatenate([self.leg_hips[:, None], self.leg_hips[:, None]
                              + np.cumsum(steps, axis=1)], axis=1)  # (6, 4, 3)
        return _to_world(pose, pts.reshape(-1, 3))

    def describe(self) -> dict:
        return {"kind": self.kind, **self.params}


def _wing_shape(rng: np.random.Generator, length: float):
    """Outline, dark base and veins of a right wing of span ``length`` (wing frame)."""
    u = rng.uniform
    n = 40
    s = 0.5 * (1.0 - np.cos(np.linspace(0.0, np.pi, n)))  # dense at base and tip
    m = u(2.2, 3.5)
    env = np.sqrt(np.clip(1.0 - s ** m, 0.0, None))
    s_le, s_te = u(0.08, 0.18), u(0.22, 0.38)
    b_le = np.minimum(1.0, s / s_le) ** 0.5
    b_te = np.minimum(1.0, s / s_te) ** 0.7
    a_le, a_te = u(0.06, 0.11), u(0.23, 0.31)
    bulge = u(-0.35, 0.25)
    x_le = length * a_le * env * b_le
    x_te = -length * a_te * env * b_te * (1.0 + bulge * (s - 0.5))
    alula_h, s_al = u(0.025, 0.06), u(0.10, 0.18)
    x_te -= length * alula_h * np.exp(-(((s - s_al) / 0.045) ** 2)) * (s > 0.02)
    y = length * s
    outline = np.concatenate([np.column_stack([x_le, y]), np.column_stack([x_te, y])[-2:0:-1]])
    s_dark = u(0.12, 0.25)
    k = s <= s_dark
    base = np.concatenate([np.column_stack([x_le[k], y[k]]),
                           np.column_stack([x_te[k], y[k]])[-1:0:-1]])
    veins = []
    fracs = np.sort(u([0.08, 0.28, 0.50, 0.72], [0.16, 0.38, 0.62, 0.85]))
    for j, f in enumerate(fracs):
        end = 0.99 - 0.06 * j - u(0.0, 0.05)
        sel = (s >= 0.06) & (s <= end)
        xv = x_le[sel] + f * (x_te[sel] - x_le[sel])
        veins.append(np.column_stack([xv, y[sel]]))
    for j, sc in ((1, u(0.38, 0.5)), (2, u(0.55, 0.7))):  # cross veins between L3-L4, L4-L5
        i = int(np.argmin(np.abs(s - sc)))
        xa = x_le[i] + fracs[j] * (x_te[i] - x_le[i])
        xb = x_le[i] + fracs[j + 1] * (x_te[i] - x_le[i])
        veins.append(np.array([[xa, y[i]], [xb, y[i] + length * u(-0.03, 0.03)]]))
    veins.append(np.column_stack([x_le, y])[s <= 0.97])  # the costa along the leading edge
    params = {"tip_roundness": m, "leading_edge": a_le, "trailing_edge": a_te,
              "chord_bulge": bulge, "alula": alula_h, "dark_base": s_dark}
    return outline, base, veins, params


def draw_unlike_fly(shape: FlyShape, rng: np.random.Generator) -> UnlikeFly:
    """A fly unlike the model, about the size of the nominal ``shape`` (the clicks' fly)."""
    u = rng.uniform
    L = shape.length * u(0.96, 1.04)
    x0 = u(-0.01, 0.01) * L
    a_h, b_h, c_h = u(0.085, 0.11) * L, u(0.13, 0.17) * L, u(0.11, 0.14) * L
    a_t, b_t, c_t = u(0.17, 0.20) * L, u(0.15, 0.18) * L, u(0.15, 0.19) * L
    neck, waist = u(0.01, 0.03) * L, u(0.0, 0.04) * L
    tilt = u(-3.0, 12.0) * D2R
    head_c = np.array([L / 2 + x0 - a_h, 0.0, u(-0.02, 0.02) * L])
    thorax_c = np.array([head_c[0] - a_h - a_t + neck, 0.0, -u(0.02, 0.06) * L])
    front = thorax_c[0] - a_t + waist
    a_a = (front - (-L / 2 + x0)) / (2.0 * math.cos(tilt))
    tail_z = u(-0.02, 0.03) * L
    abd_c = np.array([front - a_a * math.cos(tilt), 0.0, tail_z - a_a * math.sin(tilt)])
    b_a, c_a = u(0.13, 0.18) * L, u(0.12, 0.16) * L
    egg = u(-0.15, 0.25)
    parts = {
        "head": _solid(head_c, 0.0, a_h, b_h, c_h, lambda s: np.ones_like(s)),
        "thorax": _solid(thorax_c, u(-5.0, 5.0) * D2R, a_t, b_t, c_t,
                         lambda s: np.ones_like(s)),
        "abdomen": _solid(abd_c, tilt, a_a, b_a, c_a, lambda s: 1.0 + egg * s, n_u=18),
    }
    W = shape.wing_length * u(0.96, 1.04)
    outline, base, veins, wparams = _wing_shape(rng, W)
    off = u(-0.025, 0.025, 3) * L
    hinges = {}
    for side, sign in WING_SIDES.items():
        h = shape.hinge_position(side) + off * np.array([1.0, sign, 1.0])
        hinges[side] = h
    # legs: hips under the thorax; standing (down and out) and folded (back and down)
    hips, seg, stand, fly = [], [], [], []
    for sign in (-1.0, 1.0):
        for i, fx in enumerate((0.55, 0.05, -0.45)):
            hips.append(thorax_c + np.array([fx * a_t, sign * 0.35 * b_t, 0.75 * c_t]))
            seg.append(L * np.array([u(0.14, 0.2), u(0.14, 0.2), u(0.1, 0.15)]))
            fwd = (0.6, 0.0, -0.7)[i]
            stand.append(np.array([[fwd, sign * 0.9, 0.6], [0.2 * fwd, sign * 0.3, 1.0],
                                   [0.6 * fwd, sign * 0.2, 1.0]]))
            fly.append(np.array([[0.3 * fwd - 0.2, sign * 0.6, 0.9],
                                 [-0.7 + u(-0.2, 0.2), sign * 0.2, 0.8],
                                 [-0.8 + u(-0.2, 0.2), sign * 0.1, 0.5]]))
    params = {
        "body_length_mm": L, "nominal_body_length_mm": shape.length, "wing_length_mm": W,
        "nominal_wing_length_mm": shape.wing_length, "abdomen_droop_deg": tilt / D2R,
        "hinge_offset_mm": off.tolist(), "shift_mm": x0, **wparams,
    }
    return UnlikeFly(parts, outline, base, veins, hinges, np.array(hips), np.array(seg),
                     np.array(stand), np.array(fly), params)
