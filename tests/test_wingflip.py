"""A wing turned over about its span is found over the track and set right (wingflip.py)."""

from __future__ import annotations

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from flytrack.kinematics import angle_of_attack, wing_angles, wing_quaternion, wing_vectors
from flytrack.model import make_state
from flytrack.wingflip import FlipConfig, resolve_wing_flips, turn_over, wing_flip_path

from helpers import same_rotation

deg = np.deg2rad
sides = st.sampled_from(["left_wing", "right_wing"])


def flapping(n=240, fps=6000.0, freq=220.0, side="right_wing", seed=0):
    """Wing quaternions (n, 4) of a beating wing: stroke +-70 deg, the leading edge leading
    (alpha 40-50 deg mid-stroke), rotation at the reversals, a little noise."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) / fps
    ph = 2 * np.pi * freq * t
    theta = deg(70) * np.sin(ph)
    phi = deg(8) * np.sin(2 * ph)
    # psi: 45 deg moving forward, 135 deg moving backward; the turn at the reversals
    psi = deg(90) - deg(45) * np.tanh(3 * np.cos(ph)) + deg(3) * rng.standard_normal(n)
    return wing_quaternion(theta, phi, psi, side)


def fastest(q, side):
    """(N,) bool: the frames where the wing moves fastest (mid-stroke)."""
    u = wing_vectors(q, side)[0]
    speed = np.linalg.norm(np.gradient(u, axis=0), axis=1)
    return speed > 0.7 * speed.max()


def mid_alpha(q, side, at=None):
    """Angle of attack (deg) at the frames ``at`` (default: where q moves fastest)."""
    a = np.rad2deg(angle_of_attack(q, side))
    return a[fastest(q, side) if at is None else at]


@given(sides, st.floats(-80, 80), st.floats(-60, 60), st.floats(-179, 179))
def test_turn_over_keeps_the_span_and_swaps_the_edges(side, theta, phi, psi):
    q = wing_quaternion(deg(theta), deg(phi), deg(psi), side)
    f = turn_over(q)
    u, c = wing_vectors(q, side)
    uf, cf = wing_vectors(f, side)
    assert np.allclose(uf, u, atol=1e-9)
    assert np.allclose(cf, -c, atol=1e-9)
    assert same_rotation(turn_over(f), q)
    a = np.rad2deg(wing_angles(f, side))
    assert np.allclose(a[:2], [theta, phi], atol=1e-6)


def test_a_correct_wing_is_left_alone():
    for side in ("left_wing", "right_wing"):
        q = flapping(side=side)
        assert np.all(mid_alpha(q, side) < 90)
        assert not wing_flip_path(q, side).any()


def test_a_span_of_turned_over_frames_is_set_right():
    side = "right_wing"
    q = flapping(side=side)
    bad = q.copy()
    bad[40:150] = turn_over(q[40:150])
    assert np.mean(mid_alpha(bad, side) > 90) > 0.3
    path = wing_flip_path(bad, side)
    assert np.array_equal(np.flatnonzero(path), np.arange(40, 150))


def test_a_wing_turned_over_from_the_start_is_set_right_and_the_other_is_not_touched():
    ql, qr = flapping(side="left_wing", seed=1), flapping(side="right_wing", seed=2)
    n = len(ql)
    T = np.zeros((n, 3))
    qb = np.tile([0.0, 0.0, 0.0, 1.0], (n, 1))
    states = make_state(T, qb, turn_over(ql), qr)
    fixed, changed = resolve_wing_flips(states)
    assert changed["left_wing"].all() and not changed["right_wing"].any()
    assert same_rotation(fixed[:, 7:11], ql)
    assert np.array_equal(fixed[:, 11:15], qr)


def test_one_frame_does_not_decide():
    """A wing whose tracked rotation drifts over 90 deg for one or two fast frames (noise)
    is not turned over: turning over costs more than those frames' evidence."""
    side = "right_wing"
    t, ph = np.arange(240), 2 * np.pi * 220 * np.arange(240) / 6000.0
    theta = deg(70) * np.sin(ph)
    psi = deg(90) - deg(45) * np.tanh(3 * np.cos(ph))
    fast = int(np.argmax(np.abs(np.cos(ph[60:120])))) + 60
    psi[fast] = deg(100) if np.cos(ph[fast]) > 0 else deg(80)  # alpha 100 deg there
    q = wing_quaternion(theta, 0 * t, psi, side)
    assert np.rad2deg(angle_of_attack(q, side))[fast] > 90
    assert not wing_flip_path(q, side).any()


def test_pinned_frames_are_kept():
    side = "left_wing"
    q = flapping(side=side, seed=3)
    bad = q.copy()
    bad[100:112] = turn_over(q[100:112])  # about half a half-stroke
    assert wing_flip_path(bad, side).sum() >= 10
    pinned = np.zeros(len(q), bool)
    pinned[105] = True
    path = wing_flip_path(bad, side, pinned=pinned)
    assert not path[105] and path[100] and path[106:112].all()


def test_a_wing_that_turns_over_smoothly_is_set_right_unless_switching_costs_more():
    """The tracked wing rolls over through 180 deg in 12 frames and stays so: set right
    from about half-way through the roll; with a switch priced above all the evidence, one
    orientation is kept for the whole track (the one with fewer fast frames wrong)."""
    side = "right_wing"
    n = 240
    ph = 2 * np.pi * 220 * np.arange(n) / 6000.0
    theta = deg(70) * np.sin(ph)
    psi = deg(90) - deg(45) * np.tanh(3 * np.cos(ph))
    roll = deg(180) * np.clip((np.arange(n) - 100) / 12, 0, 1)
    q = wing_quaternion(theta, 0 * ph, psi + roll, side)
    path = wing_flip_path(q, side)
    assert not path[:100].any() and path[113:].all()
    assert np.all(mid_alpha(np.where(path[:, None], turn_over(q), q), side) < 90)
    rigid = wing_flip_path(q, side, FlipConfig(switch_frames=200.0))
    assert rigid.all() or not rigid.any()


def test_the_tracker_sets_right_a_wing_started_turned_over(tmp_path_factory):
    """Started with its left wing turned over (the silhouette barely differs), the track
    comes out with the leading edge leading, and says which frames it turned over."""
    from dataclasses import replace

    from flytrack.io import load_recording
    from flytrack.prior import read_pose_csv
    from flytrack.track import TrackConfig, track_recording

    from helpers import model_fly_recording

    flight = model_fly_recording(tmp_path_factory, "flip", frames=48, size=256, fly_px=80.0,
                                 seed=5)
    rec = load_recording(flight)
    truth = read_pose_csv(flight / "truth.csv")
    start = truth[0].copy()
    start[7:11] = turn_over(start[7:11])
    cfg = TrackConfig()
    off = track_recording(rec, frames=range(0, 48), initial=start,
                          config=replace(cfg, flip=FlipConfig(enabled=False)))
    on = track_recording(rec, frames=range(0, 48), initial=start, config=cfg)
    at = fastest(truth[:48, 7:11], "left_wing")
    true_alpha = mid_alpha(truth[:48, 7:11], "left_wing", at)
    assert np.all(true_alpha < 90)
    assert np.median(mid_alpha(off.state[:, 7:11], "left_wing", at)) > 90  # as tracked: over
    err = np.abs(mid_alpha(on.state[:, 7:11], "left_wing", at) - true_alpha)
    assert np.median(err) < 15
    assert len(on.turned_over["left_wing"]) > 24 and off.turned_over == {}


def test_frames_without_a_pose_break_the_chain_and_stay_empty():
    side = "right_wing"
    q = flapping(side=side)
    bad = q.copy()
    bad[40:150] = turn_over(q[40:150])
    bad[95:100] = np.nan
    path = wing_flip_path(bad, side)
    assert not path[95:100].any() and path[40:95].all() and path[100:150].all()
