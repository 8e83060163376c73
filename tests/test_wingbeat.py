"""The wingbeat before and after: a wing far from where the neighbouring beats had it
(wingbeat.py), and the search that fits it again from there (span_search.py)."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from flytrack.kinematics import wing_quaternion
from flytrack.wingbeat import local_period, wingbeat_starts


def _stroke(n: int, fps: float, f0: float, f1: float, seed: int = 0) -> np.ndarray:
    """Two wings' stroke (rad) of a wingbeat whose frequency goes from f0 to f1 Hz, with a
    second harmonic and a little noise."""
    f = np.linspace(f0, f1, n)
    phase = 2 * np.pi * np.cumsum(f) / fps
    s = np.deg2rad(65.0) * np.sin(phase) + np.deg2rad(8.0) * np.sin(2 * phase + 1.0)
    rng = np.random.default_rng(seed)
    return np.stack([s, 0.95 * s], axis=1) + rng.normal(0.0, np.deg2rad(2.0), (n, 2))


@settings(max_examples=25, deadline=None)
@given(st.floats(150.0, 300.0), st.sampled_from([3000.0, 6000.0, 12000.0]),
       st.floats(-0.3, 0.3), st.integers(0, 10_000))
def test_the_period_is_the_wingbeats_whatever_the_frame_rate(f0, fps, drift, seed):
    f1 = f0 * (1.0 + drift)
    n = int(6 * fps / min(f0, f1))  # six beats
    period = local_period(_stroke(n, fps, f0, f1, seed), fps)
    true = fps / np.linspace(f0, f1, n)
    inside = slice(n // 6, n - n // 6)  # a beat in from either end
    assert np.all(period[inside] > 0)
    assert np.max(np.abs(period[inside] - true[inside])) <= 0.08 * true[inside].max() + 1


def test_no_period_where_the_stroke_does_not_repeat():
    rng = np.random.default_rng(3)
    n, fps = 240, 6000.0
    still = np.full((n, 2), 0.3) + rng.normal(0.0, 0.01, (n, 2))  # wings folded
    assert not np.any(local_period(still, fps) > 0)
    noise = rng.uniform(-1.2, 1.2, (n, 2))  # nothing periodic
    assert np.mean(local_period(noise, fps) > 0) < 0.05
    s = _stroke(n, fps, 220.0, 220.0)
    s[:100] = 0.3 + rng.normal(0.0, 0.01, (100, 2))  # folded, then flapping
    p = local_period(s, fps)
    assert not np.any(p[:40] > 0)
    assert np.all(np.abs(p[140:210] - fps / 220.0) <= 1.5)


def _states(n: int, fps: float, f: float) -> np.ndarray:
    """A body at rest and both wings beating at f Hz (stroke, deviation, rotation)."""
    phase = 2 * np.pi * f * np.arange(n) / fps
    theta = np.deg2rad(60.0) * np.sin(phase)
    phi = np.deg2rad(10.0) * np.sin(2 * phase)
    psi = np.deg2rad(90.0) + np.deg2rad(40.0) * np.cos(phase)
    x = np.zeros((n, 15))
    x[:, 6] = 1.0
    x[:, 7:11] = wing_quaternion(theta, phi, psi, "left_wing")
    x[:, 11:15] = wing_quaternion(theta, phi, psi, "right_wing")
    return x


def test_a_wing_the_neighbouring_beats_put_elsewhere_is_offered_their_poses():
    n, fps, f = 150, 6000.0, 240.0  # a beat is 25 frames
    x = _states(n, fps, f)
    k = 70
    bad = x.copy()
    theta = np.deg2rad(60.0) * np.sin(2 * np.pi * f * k / fps)
    bad[k, 7:11] = wing_quaternion(theta + np.deg2rad(45.0), 0.0, np.deg2rad(90.0),
                                   "left_wing")
    starts = wingbeat_starts(bad, np.ones(n, bool), fps)
    assert list(starts) == [(k, "left_wing")]  # only the wing the track lost, only there
    before, after = starts[(k, "left_wing")]
    np.testing.assert_array_equal(before, bad[k - 25, 7:11])
    np.testing.assert_array_equal(after, bad[k + 25, 7:11])
    # a frame not fitted is neither read nor offered anything
    usable = np.ones(n, bool)
    usable[k + 25] = False  # without the beat after: the two before
    before, earlier = wingbeat_starts(bad, usable, fps)[(k, "left_wing")]
    np.testing.assert_array_equal(before, bad[k - 25, 7:11])
    np.testing.assert_array_equal(earlier, bad[k - 50, 7:11])
    usable[k - 50] = False
    assert (k, "left_wing") not in wingbeat_starts(bad, usable, fps)
    usable = np.ones(n, bool)
    usable[k] = False
    assert wingbeat_starts(bad, usable, fps) == {}
    # a track that keeps the beat is offered nothing
    assert wingbeat_starts(x, np.ones(n, bool), fps) == {}
