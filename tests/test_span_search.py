"""A wing's rotation about its span searched again where its edges fit badly (span_search.py)."""

from __future__ import annotations

from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from flytrack.filter import FilterConfig, process_noise, update
from flytrack.init import registration_model
from flytrack.io import load_recording
from flytrack.kinematics import wing_angles, wing_quaternion, wing_vectors
from flytrack.model import FlyShape
from flytrack.prior import read_pose_csv
from flytrack.quality import EVIDENCE, PART_STATUS_COLUMNS, QualityConfig, tracking_rules
from flytrack.recover import mean_iou, part_masks, silhouette_iou
from flytrack.register import RegisterConfig, frame_targets, register
from flytrack.segment import SegmentConfig, make_segmenters
from flytrack.span_search import (
    SpanSearchConfig,
    search_frame,
    search_span_rotations,
    span_move_deg,
    turned_about_span,
    turned_in_plane,
    two_view_axis,
)
from flytrack.synth import SynthConfig, synthesize
from flytrack.track import TrackResult

sides = st.sampled_from(["left_wing", "right_wing"])


def _turn_deg(a, b):
    return np.rad2deg((Rotation.from_quat(a).inv() * Rotation.from_quat(b)).magnitude())


def _both_wings_at(stroke, dev, psi):
    """A state, the body unturned at the origin, both wings at these angles (deg)."""
    x = np.zeros(15)
    x[3:7] = [0.0, 0.0, 0.0, 1.0]
    x[7:11] = wing_quaternion(*np.deg2rad([stroke, dev, psi]), "left_wing")
    x[11:15] = wing_quaternion(*np.deg2rad([stroke, dev, psi]), "right_wing")
    return x


@given(st.floats(-80, 80), st.floats(-40, 40), st.floats(10, 170), st.floats(-90, 90), sides)
def test_a_wing_turned_about_its_span_keeps_its_span_and_turns_its_chord(stroke, dev, psi,
                                                                          deg, side):
    x = _both_wings_at(stroke, dev, psi)
    y = turned_about_span(x, side, deg)
    sl = slice(7, 11) if side == "left_wing" else slice(11, 15)
    other = slice(11, 15) if side == "left_wing" else slice(7, 11)
    span0, chord0 = wing_vectors(x[sl][None], side)
    span1, chord1 = wing_vectors(y[sl][None], side)
    np.testing.assert_allclose(span1, span0, atol=1e-9)  # the span stays
    turn = np.rad2deg(np.arccos(np.clip(np.sum(chord0 * chord1), -1, 1)))
    assert turn == pytest.approx(abs(deg), abs=1e-4)  # the chord turns about it by deg
    np.testing.assert_array_equal(y[other], x[other])  # the other wing and the body stay
    np.testing.assert_array_equal(y[:7], x[:7])
    assert _turn_deg(turned_about_span(y, side, -deg)[sl], x[sl]) < 1e-6  # and back
    # its angles: the same stroke and deviation
    a0, a1 = wing_angles(x[sl], side), wing_angles(y[sl], side)
    np.testing.assert_allclose(a1[:2], a0[:2], atol=1e-7)


@pytest.fixture(scope="module")
def clean(tmp_path_factory):
    out = tmp_path_factory.mktemp("span") / "rec"
    synthesize(out, SynthConfig(fly="model", frames=6, size=320, fly_px=80.0, seed=31, noise=0.0,
                                motion_blur=False, defocus=False, masks=False))
    rec = load_recording(out)
    return rec, read_pose_csv(out / "truth.csv"), registration_model(FlyShape())


def _fitted_turned(clean, k: int, deg: float):
    """Frame k's edges (a correspond function), one frame's process noise, and the fit
    (10 iterations) from the truth with the right wing turned by deg about its span."""
    rec, truth, model = clean
    targets = frame_targets(rec, k, search_px=10.0)

    def correspond(z):
        return register(model, z, rec.cameras, targets)

    P = process_noise(FilterConfig(), 1.0 / rec.fps)
    start = turned_about_span(truth[k], "right_wing", deg)
    return correspond, P, update(model, start, P, correspond,
                                 FilterConfig(iterations=10, full_every=1))


@pytest.mark.parametrize(("k", "deg"), [(3, -50.0), (3, 50.0), (3, -130.0), (5, -110.0)])
def test_a_wing_the_fit_left_turned_about_its_span_is_found_again(clean, k, deg):
    # (turned by more than 90 deg: the fit leaves it 84-125 deg off, where starts turned
    # by 60 do not reach it)
    rec, truth, model = clean
    correspond, P, fit = _fitted_turned(clean, k, deg)
    assert _turn_deg(fit.x[11:15], truth[k][11:15]) > 30  # fitting longer does not undo it
    x, changed = search_frame(model, fit.x, correspond, P, FilterConfig(), SpanSearchConfig(),
                              ["right_wing"])
    assert changed == ["right_wing"]
    # there, or turned over (a turn of 180 deg about the span leaves a flat wing's
    # silhouette: the turn-over is resolved after the search, by the motion, wingflip.py)
    over = turned_about_span(truth[k], "right_wing", 180.0)
    assert min(_turn_deg(x[11:15], truth[k][11:15]), _turn_deg(x[11:15], over[11:15])) < 5
    assert _turn_deg(x[7:11], truth[k][7:11]) < 5


@given(st.floats(-80, 80), st.floats(-40, 40), st.floats(10, 170), st.floats(-170, 170),
       st.floats(0, 150), sides)
def test_the_span_moves_by_a_turn_away_from_it_and_not_by_one_about_it(stroke, dev, psi, deg,
                                                                      tilt, side):
    x = _both_wings_at(stroke, dev, psi)
    sl = slice(7, 11) if side == "left_wing" else slice(11, 15)
    about = turned_about_span(x, side, deg)
    assert span_move_deg(x, about, side) < 1e-4
    # turned about the wing's own chord-normal (its z axis) by tilt: the span moves by tilt
    tilted = x.copy()
    tilted[sl] = (Rotation.from_quat(x[sl]) * Rotation.from_euler("z", tilt, degrees=True)
                  ).as_quat()
    assert span_move_deg(x, tilted, side) == pytest.approx(tilt, abs=1e-4)
    other = "right_wing" if side == "left_wing" else "left_wing"
    assert span_move_deg(x, tilted, other) < 1e-4


def test_a_turned_fit_that_moves_a_span_further_than_the_limit_is_not_taken(clean):
    _, _, model = clean
    correspond, P, fit = _fitted_turned(clean, 3, 50.0)
    # the fit from the wing turned back moves both spans a little: within 30 deg it is
    # taken (as in the test above), within a hundredth of a degree it is not
    for limit, taken in ((30.0, ["right_wing"]), (0.01, [])):
        x, changed = search_frame(model, fit.x, correspond, P, FilterConfig(),
                                  SpanSearchConfig(max_span_move_deg=limit), ["right_wing"])
        assert changed == taken
        if not taken:
            np.testing.assert_array_equal(x, fit.x)


def test_a_wing_is_turned_further_than_90_deg_only_where_it_is_whole_and_fits_far_better(
        clean):
    rec, truth, model = clean
    k = 5
    correspond, P, fit = _fitted_turned(clean, k, -110.0)
    over = turned_about_span(truth[k], "right_wing", 180.0)

    def off(x):
        return min(_turn_deg(x[11:15], truth[k][11:15]), _turn_deg(x[11:15], over[11:15]))

    cfg = SpanSearchConfig()
    found = {}
    for name, c, cut in [("whole", cfg, {"right_wing": 0}), ("cut in one", cfg, {"right_wing": 1}),
                         ("cut in two", cfg, {"right_wing": 2}),
                         ("any cut", replace(cfg, far_max_views_cut=None), {"right_wing": 3}),
                         ("no far gain", replace(cfg, far_gain=1.0), None)]:
        x, _ = search_frame(model, fit.x, correspond, P, FilterConfig(), c, ["right_wing"],
                            cut=cut)
        found[name] = off(x)
    assert found["whole"] < 5 and found["cut in one"] < 5 and found["any cut"] < 5
    # not whole in two views: the turns of 60 deg only, which do not reach it
    assert found["cut in two"] > 20
    assert found["no far gain"] > 20  # a turn so far is taken only where it fits far_gain better


def test_wings_whose_edges_fit_are_left_as_they_are(clean):
    rec, truth, model = clean
    for k in (1, 3, 5):
        targets = frame_targets(rec, k, search_px=10.0)
        x, changed = search_frame(model, truth[k],
                                  lambda z, t=targets: register(model, z, rec.cameras, t),
                                  process_noise(FilterConfig(), 1.0 / rec.fps), FilterConfig(),
                                  SpanSearchConfig(), ["left_wing", "right_wing"])
        assert changed == []
        np.testing.assert_array_equal(x, truth[k])


def test_a_finished_track_is_searched_where_a_wing_fits_worse_than_the_tracks_wings(clean):
    rec, truth, model = clean
    n = len(truth)
    state = truth.copy()
    state[3] = turned_about_span(truth[3], "right_wing", 50.0)
    status = ["ok"] * n
    status[3] = "poor_fit"  # as a pass judged the turned wing
    parts = {c: ["ok"] * n for c in PART_STATUS_COLUMNS}
    parts["right_wing_status"][3] = "poor_fit"
    result = TrackResult(
        frames=np.arange(n), fps=rec.fps, state=state, covariance=np.zeros((n, 15, 15)),
        residual_px=np.ones(n), correspondences=np.ones((n, 3), int), iou=np.ones((n, 3)),
        status=status, iterations=np.ones(n, int), used_prior=np.zeros(n, bool),
        shape=FlyShape(), camera_names=rec.camera_names, timing={}, part_status=parts,
        evidence={name: np.full(n, np.nan) for name in EVIDENCE})
    rc = RegisterConfig(search_px=10.0)
    rules = tracking_rules(QualityConfig())
    out = search_span_rotations(rec, result, make_segmenters(rec, SegmentConfig()),
                                filter_cfg=FilterConfig(), register_cfg=rc,
                                cfg=SpanSearchConfig(workers=1), read_workers=0, rules=rules)
    # the frames fitted in two processes: the same result
    two = search_span_rotations(rec, result, make_segmenters(rec, SegmentConfig()),
                                filter_cfg=FilterConfig(), register_cfg=rc,
                                cfg=SpanSearchConfig(workers=2), read_workers=0, rules=rules)
    np.testing.assert_array_equal(two.state, out.state)
    assert two.span_searched == out.span_searched
    assert 3 in out.span_searched["right_wing"]
    # every wing where it is: the one turned back, the others left or moved within a few deg
    for k in range(n):
        for sl in (slice(7, 11), slice(11, 15)):
            assert _turn_deg(out.state[k, sl], truth[k, sl]) < 5
    moved = set(out.span_searched["left_wing"] + out.span_searched["right_wing"])
    for k in set(range(n)) - moved:
        np.testing.assert_array_equal(out.state[k], truth[k])
        # a frame the search left is judged as the passes left it
        assert out.status[k] == "ok" and out.residual_px[k] == 1.0
        assert np.isnan(out.evidence["right_wing_precision"][k])
    # the frame it turned back is judged again at its new pose: ok, its measures its own
    assert out.status[3] == "ok" and out.part_status["right_wing_status"][3] == "ok"
    assert out.evidence["right_wing_precision"][3] > 0.8
    assert 0 < out.residual_px[3] < 1.0 and np.all(out.iou[3] > 0.6)
    assert out.correspondences[3].sum() > 3
    off = search_span_rotations(rec, result, make_segmenters(rec, SegmentConfig()),
                                filter_cfg=FilterConfig(), register_cfg=rc,
                                cfg=SpanSearchConfig(enabled=False), read_workers=0)
    np.testing.assert_array_equal(off.state, state)


unit = st.lists(st.floats(-1, 1), min_size=3, max_size=3).map(np.array).filter(
    lambda v: np.linalg.norm(v) > 0.1).map(lambda v: v / np.linalg.norm(v))


@given(st.floats(-80, 80), st.floats(-40, 40), st.floats(10, 170), unit, st.floats(-90, 90),
       sides)
def test_a_wing_turned_in_a_plane_turns_its_span_about_the_planes_normal(stroke, dev, psi,
                                                                         axis, deg, side):
    x = np.zeros(15)
    x[3:7] = Rotation.from_euler("ZYX", [30.0, 40.0, -20.0], degrees=True).as_quat()
    x[7:11] = wing_quaternion(*np.deg2rad([stroke, dev, psi]), "left_wing")
    x[11:15] = wing_quaternion(*np.deg2rad([stroke, dev, psi]), "right_wing")
    y = turned_in_plane(x, side, axis, deg)
    sl = slice(7, 11) if side == "left_wing" else slice(11, 15)
    other = slice(11, 15) if side == "left_wing" else slice(7, 11)
    np.testing.assert_array_equal(y[:7], x[:7])  # the body and the other wing stay
    np.testing.assert_array_equal(y[other], x[other])
    body = Rotation.from_quat(x[3:7])
    # the wing, seen from the world, turned by deg about the axis
    before = body * Rotation.from_quat(x[sl])
    after = body * Rotation.from_quat(y[sl])
    turn = after * before.inv()
    np.testing.assert_allclose(turn.as_rotvec(), np.deg2rad(deg) * axis, atol=1e-7)
    assert _turn_deg(turned_in_plane(y, side, axis, -deg)[sl], x[sl]) < 1e-6  # and back


def _fake_corr(counts):
    cams = np.concatenate([np.full(n, c) for c, n in enumerate(counts)]).astype(int)
    return SimpleNamespace(camera=cams, group=np.full(len(cams), 2))  # the right wing's


def test_the_plane_of_two_views_is_found_only_where_two_views_see_the_wing_along_it():
    model = registration_model(FlyShape())
    x = np.zeros(15)
    x[3:7] = [0.0, 0.0, 0.0, 1.0]
    x[7:11] = wing_quaternion(0.0, 0.0, np.pi / 2, "left_wing")
    x[11:15] = wing_quaternion(0.0, 0.0, np.pi / 2, "right_wing")  # span along +y
    hinge = model.transform(x, "right_wing", np.zeros((1, 3)))[0]
    # cameras 0 and 1 span the plane z = hinge z (it holds the span); camera 2 looks down
    cams = [SimpleNamespace(center=hinge + d) for d in ([100.0, 0, 0], [0, -100.0, 0],
                                                        [0, 0, -100.0])]
    cfg = SpanSearchConfig()
    normal = two_view_axis(model, x, _fake_corr([20, 20, 0]), "right_wing", cams, cfg)
    np.testing.assert_allclose(np.abs(normal), [0.0, 0.0, 1.0], atol=1e-9)
    assert two_view_axis(model, x, _fake_corr([20, 20, 20]), "right_wing", cams, cfg) is None
    assert two_view_axis(model, x, _fake_corr([20, 20, 3]), "right_wing", cams, cfg) is not None
    assert two_view_axis(model, x, _fake_corr([20, 0, 0]), "right_wing", cams, cfg) is None
    # cameras 0 and 2 span the plane y = hinge y, across the span: not along it
    assert two_view_axis(model, x, _fake_corr([20, 0, 20]), "right_wing", cams, cfg) is None
    off = replace(cfg, plane_offsets_deg=())
    assert two_view_axis(model, x, _fake_corr([20, 20, 0]), "right_wing", cams, off) is None


@pytest.fixture(scope="module")
def two_views(tmp_path_factory):
    out = tmp_path_factory.mktemp("span2") / "rec"
    # a take-off's first frames: both wings' spans close to the plane of the two views
    synthesize(out, SynthConfig(scenario="takeoff", fly="model", frames=3, size=320,
                                fly_px=80.0, seed=32, cameras=2, noise=0.0, motion_blur=False,
                                defocus=False, masks=False))
    rec = load_recording(out)
    return rec, read_pose_csv(out / "truth.csv"), registration_model(FlyShape())


def test_a_wing_two_views_see_along_their_plane_is_turned_back_where_it_covers_them(two_views):
    rec, truth, model = two_views
    P = process_noise(FilterConfig(), 1.0 / rec.fps)
    cfg = SpanSearchConfig()
    tried = 0
    for k in (1,):
        targets = frame_targets(rec, k, search_px=10.0)

        def correspond(z, t=targets):
            return register(model, z, rec.cameras, t)

        def overlap(z, t=targets):
            return mean_iou(silhouette_iou(part_masks(model, z, rec.cameras, t), t))

        for side, sl in (("left_wing", slice(7, 11)), ("right_wing", slice(11, 15))):
            axis = two_view_axis(model, truth[k], correspond(truth[k]), side, rec.cameras, cfg)
            if axis is None:
                continue
            start = turned_in_plane(truth[k], side, axis, 40.0)
            fit = update(model, start, P, correspond, FilterConfig(iterations=10, full_every=1))
            if _turn_deg(fit.x[sl], truth[k][sl]) < 20:
                continue  # the fit found it by itself
            tried += 1
            x, changed = search_frame(model, fit.x, correspond, P, FilterConfig(), cfg, [side],
                                      rec.cameras, overlap)
            assert changed == [side]
            for _ in range(cfg.rounds - 1):  # as the track's search does: again while it moves
                if changed:
                    x, changed = search_frame(model, x, correspond, P, FilterConfig(), cfg,
                                              [side], rec.cameras, overlap)
            assert _turn_deg(x[sl], truth[k][sl]) < 10
    assert tried  # the recording has such a wing


def test_a_wing_is_fitted_again_from_the_neighbouring_beats_only_where_the_images_agree(
        two_views):
    rec, truth, model = two_views
    P = process_noise(FilterConfig(), 1.0 / rec.fps)
    # the wingbeats' starts alone: no turn in the plane of the views or about the span
    cfg = replace(SpanSearchConfig(), plane_offsets_deg=(), offsets_deg=())
    k = 1
    targets = frame_targets(rec, k, search_px=10.0)

    def correspond(z):
        return register(model, z, rec.cameras, targets)

    def overlap(z):
        return mean_iou(silhouette_iou(part_masks(model, z, rec.cameras, targets), targets))

    tried = 0
    for side, sl in (("left_wing", slice(7, 11)), ("right_wing", slice(11, 15))):
        axis = two_view_axis(model, truth[k], correspond(truth[k]), side, rec.cameras,
                             SpanSearchConfig())
        if axis is None:
            continue
        fit = update(model, turned_in_plane(truth[k], side, axis, 40.0), P, correspond,
                     FilterConfig(iterations=10, full_every=1))
        if _turn_deg(fit.x[sl], truth[k][sl]) < 20:
            continue  # the fit found it by itself
        tried += 1
        # offered where the beats before and after had it (here: the truth, and a pose
        # turned the other way), the search takes the one the images agree with
        wrong = turned_in_plane(truth[k], side, axis, -40.0)[sl]
        x, changed = search_frame(model, fit.x, correspond, P, FilterConfig(), cfg, [side],
                                  rec.cameras, overlap, {side: [wrong, truth[k][sl]]})
        assert changed == [side]
        assert _turn_deg(x[sl], truth[k][sl]) < 10
        # a wing where it is is not moved to where a beat puts it wrongly
        x, changed = search_frame(model, truth[k], correspond, P, FilterConfig(), cfg, [side],
                                  rec.cameras, overlap, {side: [wrong]})
        assert changed == []
        np.testing.assert_array_equal(x, truth[k])
        # nor is anything offered without the overlap to judge by
        x, changed = search_frame(model, fit.x, correspond, P, FilterConfig(), cfg, [side],
                                  None, None, {side: [truth[k][sl]]})
        assert changed == []
    assert tried  # the recording has such a wing
