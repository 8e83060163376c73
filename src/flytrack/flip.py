"""A wing turned over about its span, found by the motion and turned back.

A flat wing's silhouette barely tells its two faces apart: turned 180 deg about its span
(leading and trailing edges swapped) it casts nearly the same shadow, and at a stroke
reversal, where the wing rotates fast, the fit can take the wrong way round and then keep
it: the angle of attack then reads 180 - alpha. Physics tells them apart: in flapping
flight the leading edge leads through mid-stroke, in both half-strokes (the geometric
angle of attack is below 90 deg there). So after each frame's fit, every wing that moves
fast (mid-stroke) with its chord pointing against its motion is a turned-over wing: it
is turned back about its span, fitted again, and kept turned back unless its silhouette
then fits clearly worse (the outline is not symmetric about the span, and sometimes says
so). The frames before it since the stroke's reversal, which were turned over too, are
turned back in the track, so that the motion prior and constant velocity predict from a
consistent history.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from .kinematics import wing_vectors
from .model import WING_SLICES

__all__ = ["FlipConfig", "leading_edge_angle", "turned_over"]

_HALF_TURN = Rotation.from_rotvec([0.0, np.pi, 0.0])  # about the wing's own span (+y)


@dataclass(frozen=True)
class FlipConfig:
    """When a wing counts as turned over: its span moves at least ``min_speed_deg_s`` (so,
    mid-stroke; the mid-stroke speed of a fruit fly's wing is about 10^5 deg/s) with its
    chord more than ``max_angle_deg`` from the motion; the turned-back fit is kept unless
    its mean residual exceeds the fit's ``max_cost_ratio`` times (plus ``slack_px``)."""

    enabled: bool = False  # measured: no better on the real-flight benchmark (README)
    min_speed_deg_s: float = 1.5e4
    # mid-stroke: also at least this fraction of the wing's peak speed over the last
    # ``peak_frames`` frames (around a reversal the chord turns over by itself)
    peak_fraction: float = 0.6
    peak_frames: int = 40
    max_angle_deg: float = 100.0
    max_cost_ratio: float = 1.25
    slack_px: float = 0.1
    max_history: int = 10


def leading_edge_angle(q_prev: np.ndarray, q: np.ndarray, side: str, dt: float,
                       min_speed_deg_s: float) -> float:
    """Angle (deg) between the chord (trailing -> leading edge) of wing quaternion ``q`` and
    the wing's motion from ``q_prev`` (dt earlier), in the plane normal to the span; NaN
    when the span moves slower than ``min_speed_deg_s`` (near a reversal)."""
    u0, _ = wing_vectors(np.asarray(q_prev, float), side)
    u1, c = wing_vectors(np.asarray(q, float), side)
    du = u1 - u0
    du = du - (du @ u1) * u1
    speed = np.linalg.norm(du)
    if not np.isfinite(speed) or np.rad2deg(speed) / dt < min_speed_deg_s:
        return float("nan")
    c = c - (c @ u1) * u1
    cos = float(c @ du / (np.linalg.norm(c) * speed))
    return float(np.rad2deg(np.arccos(np.clip(cos, -1.0, 1.0))))


def span_speeds(states: np.ndarray, side: str, dt: float) -> np.ndarray:
    """The wing's span speed (deg/s) between consecutive states (N, 15) -> (N - 1,)."""
    u, _ = wing_vectors(np.asarray(states, float)[:, WING_SLICES[side]], side)
    cos = np.clip(np.sum(u[1:] * u[:-1], axis=1), -1.0, 1.0)
    return np.rad2deg(np.arccos(cos)) / dt


def turned_over(state: np.ndarray, side: str) -> np.ndarray:
    """The state with wing ``side`` turned 180 deg about its span."""
    out = np.array(state, float, copy=True)
    sl = WING_SLICES[side]
    out[sl] = (Rotation.from_quat(out[sl]) * _HALF_TURN).as_quat()
    return out
