"""A wing turned over about its span, found over the whole track and set right.

A flat wing seen from any side makes almost the same silhouette with its leading and
trailing edges swapped (turned 180 deg about its span), so one frame's images cannot tell
the two apart and a tracked wing can sit turned over for many wingbeats: its angle of
attack then reads ``180 - alpha``. Physics tells them apart: in flapping flight the
leading edge leads, so through mid-stroke (where the wing moves fast) the geometric angle
of attack is below 90 deg in both half-strokes, and the wing turns over only at the stroke
reversals, by about 90-180 deg spread over several frames.

Each wing is given two hypotheses at every frame, as tracked and turned over, and the
sequence of hypotheses is chosen over the whole track (Viterbi) to minimise

- the frames moving fast whose angle of attack would exceed 90 deg (weighted by how fast
  the wing moves: at a reversal the direction of motion says nothing), plus
- ``turn_cost`` per degree that the chosen wing turns between consecutive frames (a
  switch between the hypotheses while the tracked wing turns smoothly costs 180 deg; a
  switch where the tracked wing itself jumped over costs nothing).

So no single frame decides: a wing is turned over only where several fast frames agree.
Frames with no pose (NaN) break the chain; poses a person set (keyframes) are kept.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from .kinematics import angle_of_attack, wing_vectors
from .model import WING_SIDES, WING_SLICES

__all__ = ["FlipConfig", "flip_result", "resolve_wing_flips", "turn_about_span", "turn_over",
           "wing_flip_path"]



@dataclass(frozen=True)
class FlipConfig:
    """Options of :func:`resolve_wing_flips`."""

    enabled: bool = True
    #: a frame counts fully once its wing's angular speed reaches this fraction of the
    #: track's 90th percentile, and not at all below ``slow`` of it (a reversal)
    fast: float = 0.6
    slow: float = 0.25
    #: the angle of attack (deg) over which a frame's cost goes from 0.1 to 0.9
    soft_deg: float = 15.0
    #: cost per degree of the chosen wing's turn from one frame to the next: a switch
    #: against a smoothly turning tracked wing (about 180 deg) costs as much as this many
    #: fast frames with the wrong angle of attack
    switch_frames: float = 2.0

    @property
    def turn_cost(self) -> float:
        return self.switch_frames / 180.0


def turn_about_span(q: np.ndarray, deg: float) -> np.ndarray:
    """Wing quaternions (..., 4) turned by ``deg`` about their own span (the wing frame's
    y axis)."""
    q = np.asarray(q, float)
    turn = Rotation.from_rotvec([0.0, np.deg2rad(deg), 0.0])
    return (Rotation.from_quat(q.reshape(-1, 4)) * turn).as_quat().reshape(q.shape)


def turn_over(q: np.ndarray) -> np.ndarray:
    """Wing quaternions (..., 4) turned 180 deg about their own span."""
    return turn_about_span(q, 180.0)


def _frame_weights(qw: np.ndarray, side: str, cfg: FlipConfig) -> np.ndarray:
    """How much each frame's direction of motion tells (0 at reversals .. 1 mid-stroke)."""
    n = len(qw)
    ok = np.all(np.isfinite(qw), axis=1)
    u = np.full((n, 3), np.nan)
    if ok.any():
        u[ok] = wing_vectors(qw[ok], side)[0]
    speed = np.linalg.norm(np.gradient(u, axis=0), axis=1) if n > 1 else np.zeros(n)
    fin = np.isfinite(speed)
    if not fin.any():
        return np.zeros(n)
    top = np.percentile(speed[fin], 90)
    if not top > 0:
        return np.zeros(n)
    w = (speed / top - cfg.slow) / (cfg.fast - cfg.slow)
    return np.where(fin, np.clip(w, 0.0, 1.0), 0.0)


def _turns(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angles (deg) between wing rotations a[i] and b[i] (NaN rows give NaN)."""
    ok = np.all(np.isfinite(a), axis=1) & np.all(np.isfinite(b), axis=1)
    out = np.full(len(a), np.nan)
    if ok.any():
        out[ok] = np.rad2deg((Rotation.from_quat(a[ok]).inv()
                              * Rotation.from_quat(b[ok])).magnitude())
    return out


def _viterbi(emit: np.ndarray, trans: np.ndarray, pinned: np.ndarray) -> np.ndarray:
    """The least-cost path of 2 states: ``emit`` (N, 2), ``trans`` (N-1, 2, 2) [from, to],
    ``pinned`` (N,) bool: state 0 forced there."""
    n = len(emit)
    big = 1e9
    emit = emit.copy()
    emit[pinned, 1] = big
    cost = emit[0].copy()
    back = np.zeros((n, 2), int)
    for t in range(1, n):
        tot = cost[:, None] + trans[t - 1]  # (from, to)
        back[t] = np.argmin(tot, axis=0)
        cost = tot[back[t], [0, 1]] + emit[t]
    path = np.zeros(n, int)
    path[-1] = int(np.argmin(cost))
    for t in range(n - 1, 0, -1):
        path[t - 1] = back[t, path[t]]
    return path


def wing_flip_path(qw: np.ndarray, side: str, cfg: FlipConfig | None = None,
                   pinned: np.ndarray | None = None, mute: np.ndarray | None = None
                   ) -> np.ndarray:
    """(N,) bool: the frames where the wing quaternions (N, 4) should be turned over.

    ``pinned`` (N,) bool: frames kept as they are; ``mute`` (N,) bool: frames whose angle
    of attack is not evidence (no fit there: a predicted pose)."""
    cfg = cfg or FlipConfig()
    qw = np.asarray(qw, float)
    n = len(qw)
    if n < 3:
        return np.zeros(n, bool)
    pinned = np.zeros(n, bool) if pinned is None else np.asarray(pinned, bool)
    alpha = np.rad2deg(angle_of_attack(qw, side))
    w = _frame_weights(qw, side, cfg)
    if mute is not None:
        w = np.where(mute, 0.0, w)
    fin = np.isfinite(alpha)
    a = np.where(fin, alpha, 90.0)
    bad = 0.5 * (1.0 + np.tanh((a - 90.0) / (cfg.soft_deg / 2.2)))  # > 90: leading edge trails
    emit = np.column_stack([w * bad, w * (1.0 - bad)])
    flipped = np.full_like(qw, np.nan)
    ok = np.all(np.isfinite(qw), axis=1)
    flipped[ok] = turn_over(qw[ok])
    prev, nxt = qw[:-1], qw[1:]
    prev_f, nxt_f = flipped[:-1], flipped[1:]
    trans = np.stack([np.stack([_turns(prev, nxt), _turns(prev, nxt_f)], -1),
                      np.stack([_turns(prev_f, nxt), _turns(prev_f, nxt_f)], -1)], 1)
    trans = np.where(np.isfinite(trans), trans, 0.0) * cfg.turn_cost  # a gap: no cost
    return _viterbi(emit, trans, pinned).astype(bool) & ok  # nothing to turn without a pose


def resolve_wing_flips(states: np.ndarray, cfg: FlipConfig | None = None,
                       pinned: np.ndarray | None = None, mute: np.ndarray | None = None
                       ) -> tuple[np.ndarray, dict]:
    """States (N, 15) with each wing turned over where :func:`wing_flip_path` says, and
    ``{wing: (N,) bool}`` of the frames changed."""
    cfg = cfg or FlipConfig()
    states = np.array(states, float, copy=True)
    changed = {}
    for side in WING_SIDES:
        sl = WING_SLICES[side]
        path = wing_flip_path(states[:, sl], side, cfg, pinned, mute)
        if path.any():
            states[path, sl] = turn_over(states[path, sl])
        changed[side] = path
    return states, changed


def flip_result(result, cfg: FlipConfig | None = None):
    """A TrackResult (track.py) with its wings turned over where :func:`wing_flip_path`
    says; its ``turned_over`` maps each wing to the frames changed. Keyframes are kept."""
    from dataclasses import replace

    cfg = cfg or FlipConfig()
    if not cfg.enabled or result.n < 3:
        return result
    frames = np.asarray(result.frames, int)
    if np.any(np.diff(frames) != 1):  # not one run of frames: motion is not continuous
        return result
    pinned = np.isin(frames, list(result.keyframes))
    mute = np.isin(np.asarray(result.status, dtype=object), ["predicted", "lost"])
    states, changed = resolve_wing_flips(result.state, cfg, pinned, mute)
    return replace(result, state=states,
                   turned_over={w: [int(f) for f in frames[m]] for w, m in changed.items()})
