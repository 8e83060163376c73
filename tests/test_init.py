"""Initialization: body shape fitted to the masks, body axis from the views, automatic start."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from flytrack.autoinit import AutoInitConfig, auto_initialize, body_axis
from flytrack.errors import RecordingError
from flytrack.io import load_recording
from flytrack.model import FlyShape
from flytrack.prior import read_pose_csv
from flytrack.register import frame_targets
from flytrack.shape_fit import body_iou, fit_body_shape, reshape
from flytrack.synth import SynthConfig, synthesize


def _first_frame(tmp_path, **kw):
    rec_dir = synthesize(tmp_path / "rec", SynthConfig(fly="model", frames=1, masks=False, **kw))
    rec = load_recording(rec_dir)
    targets = frame_targets(rec, 0)
    truth = read_pose_csv(rec_dir / "truth.csv")[0]
    shape = FlyShape(**json.loads((rec_dir / "synth.json").read_text())["shape"])
    return rec, targets, truth, shape


def test_reshape_keeps_the_centre_and_scales_the_length():
    s = FlyShape()
    r = reshape(s, np.r_[np.log(1.1), np.zeros(len(s.body_radius) - 2), 0.0])
    extent = lambda sh: sh.head_tip[0] - sh.tail[0]  # noqa: E731
    assert extent(r) == pytest.approx(1.1 * extent(s), rel=1e-9)
    mid = lambda sh: 0.5 * (sh.head_tip[0] + sh.tail[0])  # noqa: E731
    assert mid(r) == pytest.approx(mid(s), abs=1e-12)
    w = reshape(s, np.r_[0.0, np.full(len(s.body_radius) - 2, np.log(0.8)), 0.0])
    assert np.allclose(np.asarray(w.body_radius), 0.8 * np.asarray(s.body_radius))


@pytest.mark.parametrize("head", [0.7, 1.3])
def test_a_larger_or_smaller_head_leaves_the_body_length_alone(head):
    """Head size grows about the head's tip: a length held (clicked) stays that length."""
    s = FlyShape()
    extent = lambda sh: sh.head_tip[0] - sh.tail[0]  # noqa: E731
    for length in (1.0, 1.1):
        r = reshape(s, np.r_[np.log(length), np.zeros(len(s.body_radius) - 2), np.log(head)])
        assert extent(r) == pytest.approx(length * extent(s), rel=1e-9)
        if length == 1.0:
            assert r.length == pytest.approx(s.length, rel=1e-12)
        assert r.head_length == pytest.approx(head * length * s.head_length, rel=1e-9)
        assert max(r.head_radius) == pytest.approx(head * max(s.head_radius), rel=1e-9)


def test_a_fly_of_another_size_is_fitted_to_within_3_percent(tmp_path):
    rec, targets, truth, true_shape = _first_frame(tmp_path, seed=151, shape_scale=1.12,
                                                   noise=0.004)
    start = FlyShape()  # the default fly: 12 % too short, and other widths
    fit = fit_body_shape(start, truth, rec.cameras, targets, fit_length=True)
    assert abs(fit.shape.length / true_shape.length - 1) < 0.03
    assert abs(start.length / true_shape.length - 1) > 0.1
    assert fit.iou_after > fit.iou_before + 0.05
    assert fit.iou_after == pytest.approx(body_iou(fit.shape, truth, rec.cameras, targets))


def test_body_axis_and_automatic_start_on_an_upside_down_fly(tmp_path):
    rec, targets, truth, true_shape = _first_frame(tmp_path, seed=3, orientation="random",
                                                   proportions=0.15)
    centre, axis, length = body_axis(rec.cameras, targets)
    x_true = Rotation.from_quat(truth[3:7]).apply([1.0, 0.0, 0.0])
    assert np.degrees(np.arccos(abs(axis @ x_true))) < 8  # a first guess, refined below
    assert np.linalg.norm(centre - truth[:3]) < 0.3  # 0.15 on the wing poses of before
    assert abs(length / true_shape.length - 1) < 0.15
    found = auto_initialize(rec.cameras, targets)
    body = (Rotation.from_quat(found.state[3:7]).inv() * Rotation.from_quat(truth[3:7]))
    assert np.degrees(body.magnitude()) < 5
    for s in (slice(7, 11), slice(11, 15)):
        w = Rotation.from_quat(found.state[s]).inv() * Rotation.from_quat(truth[s])
        assert np.degrees(w.magnitude()) < 15
    assert found.iou > 0.75 and found.residual_px < 1.5
    # a runner-up with another body that fits about as well is a failure said, not a pick:
    # with margins that make every runner-up a tie, the start is reported as ambiguous
    tie = AutoInitConfig(ambiguity_margin=1.0, tie_margin=1.0, keep_bodies=2,
                         distinct_body_deg=0.0)
    with pytest.raises(RecordingError, match="about equally well"):
        auto_initialize(rec.cameras, targets, cfg=tie)
    # a fly found again: near its last good pose, the tie goes to the nearer body
    near = auto_initialize(rec.cameras, targets, cfg=tie, near=truth, near_deg=40.0)
    body = (Rotation.from_quat(near.state[3:7]).inv() * Rotation.from_quat(truth[3:7]))
    assert np.degrees(body.magnitude()) < 5
    # and only bodies within reach are tried: near the fly turned end for end, the pose
    # found is the reversed one, whatever the masks prefer
    turned = truth.copy()
    turned[3:7] = (Rotation.from_quat(truth[3:7]) * Rotation.from_euler("z", 180,
                                                                        degrees=True)).as_quat()
    loose = AutoInitConfig(min_iou=0.0, max_residual_px=1e3, min_wing_precision=0.0)
    rev = auto_initialize(rec.cameras, targets, cfg=loose, near=turned, near_deg=40.0)
    body = (Rotation.from_quat(rev.state[3:7]).inv() * Rotation.from_quat(turned[3:7]))
    assert np.degrees(body.magnitude()) < 45


def test_polygon_spans_match_opencv_but_for_edge_pixels():
    """The compiled fill (pixel centres inside, as row spans) against OpenCV's (every pixel
    an edge touches): inside, the same; only pixels next to the outline may differ."""
    import cv2

    from flytrack.kernels import polygon_spans

    rng = np.random.default_rng(5)
    t = np.linspace(0, 2 * np.pi, 24, endpoint=False)
    polys = []
    for _ in range(20):  # star-shaped (non-convex) polygons at random places and sizes
        r = rng.uniform(4, 14) * (1 + 0.4 * rng.uniform(-1, 1, t.size))
        c = rng.uniform(10, 30, 2)
        polys.append(np.column_stack([c[0] + r * np.cos(t), c[1] + r * np.sin(t)]))
    polys = np.array(polys)
    polys[3, 5] = np.nan  # a polygon with a non-finite vertex is left empty
    starts, spans = polygon_spans(polys, 40, 44)
    assert starts[3] == starts[4]
    assert np.all((spans[:, 1] < spans[:, 2]) & (spans[:, 2] <= 44) & (spans[:, 0] < 40))
    for i in (0, 1, 2, *range(4, 20)):
        got = np.zeros((40, 44), bool)
        for r, c0, c1 in spans[starts[i]:starts[i + 1]]:
            assert not got[r, c0:c1].any()  # spans of one polygon never overlap
            got[r, c0:c1] = True
        ref = np.zeros((40, 44), np.uint8)
        cv2.fillPoly(ref, [np.round(polys[i] * 16).astype(np.int32)], 1, cv2.LINE_8, 4)
        edge = cv2.polylines(np.zeros_like(ref), [np.round(polys[i] * 16).astype(np.int32)],
                             True, 1, 1, cv2.LINE_8, 4)
        edge = cv2.dilate(edge, np.ones((3, 3), np.uint8)) > 0
        diff = got != (ref > 0)
        assert not (diff & ~edge).any()
        assert got.sum() > 0.6 * ref.sum()


def test_placement_scores_equal_a_direct_count(tmp_path):
    """The span sums of wing placement (:class:`_View`) against IoUs counted on drawn masks."""
    from flytrack.autoinit import AutoInitConfig, _global_quats, _Grid, _View
    from flytrack.model import FlyModel

    rec, targets, truth, shape = _first_frame(tmp_path, seed=4)
    cfg = AutoInitConfig()
    coarse = FlyModel(shape, n_u=16, n_v=12, n_wing=16)
    grid = _Grid(coarse, _global_quats(cfg, cfg.rotations), cfg)
    v = _View(coarse, truth, grid, rec.cameras[0], targets[0], 60.0)
    assert v.body.any() and v.fg.any()
    rng = np.random.default_rng(0)
    for side, other in (("left_wing", "right_wing"), ("right_wing", "left_wing")):
        covered = v.body | v.mask(other, int(rng.integers(len(grid.q[other]))))
        got = v.iou(side, covered)
        assert got.shape == (len(grid.q[side]),)
        for k in rng.choice(len(got), 12, replace=False):
            u = covered | v.mask(side, int(k))
            want = np.count_nonzero(u & v.fg) / (np.count_nonzero(u | v.fg) + v.fg_outside)
            assert got[k] == pytest.approx(want, rel=1e-12)
        assert 0 < got.max() <= 1
def test_a_wing_through_the_body_or_turned_over_is_not_tried():
    from flytrack.autoinit import _leading_edge_up, wing_inside_body
    from flytrack.kinematics import wing_quaternion
    from flytrack.model import FlyModel

    model = FlyModel(FlyShape(), n_u=16, n_v=12, n_wing=24)
    # spread out sideways, and folded back over the back: out of the body
    out = wing_quaternion(np.deg2rad([0.0, -80.0]), np.deg2rad([0.0, 10.0]),
                          np.deg2rad([45.0, 80.0]), "right_wing")
    assert np.all(wing_inside_body(model, out, "right_wing") == 0)
    # pointing from its hinge back along the abdomen, inside it: through the body
    from flytrack.init import _wing_rotation

    through = _wing_rotation(np.array([-1.0, -0.12, 0.15]), "right_wing")
    assert wing_inside_body(model, through[None], "right_wing")[0] > 0.1
    psi = np.deg2rad([45.0, 135.0, 200.0, -90.0, -120.0])
    q = wing_quaternion(np.zeros(5), np.zeros(5), psi, "left_wing")
    assert _leading_edge_up(q, "left_wing", 30.0).tolist() == [True, True, True, False,
                                                               False]


def test_the_wings_size_is_fitted_to_the_foreground(tmp_path):
    from flytrack.shape_fit import fit_wing_scale, scale_wings

    rec, targets, truth, true_shape = _first_frame(tmp_path, seed=152, noise=0.004)
    start = scale_wings(true_shape, 0.8)
    fit = fit_wing_scale(start, truth, rec.cameras, targets)
    assert fit.iou_after > fit.iou_before
    assert fit.shape.wing_length == pytest.approx(true_shape.wing_length, rel=0.05)
    assert fit.shape.length == start.length  # the body as it was


@settings(max_examples=40, deadline=None)
@given(st.floats(-3.0, 3.0), st.floats(-3.0, 3.0))
def test_a_wing_profile_keeps_span_hinge_and_edges(c1, c2):
    from flytrack.shape_fit import wing_profile

    shape = FlyShape()
    out = wing_profile(shape, c1, c2)
    w0, w1 = np.asarray(shape.wing_outline), np.asarray(out.wing_outline)
    assert np.array_equal(w0[:, 1], w1[:, 1])  # span coordinates as they were
    assert np.all(np.sign(w0[:, 0]) == np.sign(w1[:, 0]))  # leading edge stays leading
    assert out.wing_length == shape.wing_length and out.hinge == shape.hinge
    assert np.allclose(np.asarray(wing_profile(shape, 0.0, 0.0).wing_outline), w0)


def _chord_centroid(shape) -> float:
    """Span fraction of the wing's area centroid (chord-weighted)."""
    w = np.asarray(shape.wing_outline)
    return float(np.sum(np.abs(w[:, 0]) * w[:, 1]) / np.sum(np.abs(w[:, 0])) / w[:, 1].max())


def test_the_wings_profile_is_fitted_to_several_frames(tmp_path):
    from flytrack.shape_fit import fit_wing_profile, wing_iou, wing_profile

    rec_dir = synthesize(tmp_path / "rec", SynthConfig(fly="model", frames=24, masks=False,
                                                       seed=153, noise=0.004))
    rec = load_recording(rec_dir)
    poses = read_pose_csv(rec_dir / "truth.csv")
    true_shape = FlyShape(**json.loads((rec_dir / "synth.json").read_text())["shape"])
    frames = [12, 15, 18, 21]
    targets = [frame_targets(rec, k) for k in frames]
    start = wing_profile(true_shape, 1.5, -1.0)  # area moved out toward the tip
    fit = fit_wing_profile(start, poses[frames], rec.cameras, targets)
    assert fit.iou_after > fit.iou_before + 0.02
    assert fit.iou_after == pytest.approx(wing_iou(fit.shape, poses[frames], rec.cameras,
                                                   targets))
    # the area's centroid back near the true wing's
    truth_c, start_c, fit_c = (_chord_centroid(s) for s in (true_shape, start, fit.shape))
    assert abs(fit_c - truth_c) < 0.3 * abs(start_c - truth_c)


def test_restarts_mirror_each_wing_and_turn_each_and_both():
    from flytrack.autoinit import _restarts
    from flytrack.kinematics import wing_angles, wing_quaternion
    from flytrack.model import WING_SLICES, make_state

    left = wing_quaternion(*np.deg2rad([-70.0, 10.0, 60.0]), "left_wing")
    right = wing_quaternion(*np.deg2rad([-60.0, 15.0, 90.0]), "right_wing")
    x = make_state(np.zeros(3), np.array([0.0, 0.0, 0.0, 1.0]), left, right)
    starts = dict(_restarts(x, 35.0))
    assert len(starts) == 8

    def angles(y):
        return {s: np.rad2deg(wing_angles(y[sl], s)) for s, sl in WING_SLICES.items()}

    a = angles(x)
    m = angles(starts["left_wing mirrored"])
    assert np.allclose(m["right_wing"], a["left_wing"])  # the mirror image, on the right
    assert np.allclose(m["left_wing"], a["left_wing"])
    both = angles(starts["left_wing and right_wing turned +35 deg"])
    one = angles(starts["right_wing turned -35 deg"])
    for s in WING_SLICES:
        assert np.allclose(both[s], a[s] + [0, 0, 35.0])
    assert np.allclose(one["right_wing"], a["right_wing"] - [0, 0, 35.0])
    assert np.allclose(one["left_wing"], a["left_wing"])


def test_grow_body_adds_to_every_radius_and_to_both_ends():
    from flytrack.shape_fit import grow_body

    s = FlyShape()
    g = grow_body(s, 0.05)
    extent = lambda sh: sh.head_tip[0] - sh.tail[0]  # noqa: E731
    assert extent(g) == pytest.approx(extent(s) + 0.1, rel=1e-9)
    assert np.allclose(np.asarray(g.body_radius)[1:-1], np.asarray(s.body_radius)[1:-1] + 0.05)
    assert np.allclose(np.asarray(g.head_radius)[1:-1], np.asarray(s.head_radius)[1:-1] + 0.05)
    assert np.all(np.asarray(grow_body(s, -10.0).body_radius)[1:-1] > 0)  # never below 0


def test_a_thinned_body_is_grown_back_to_the_edges(tmp_path):
    """A shape thinner than the animal (as one fitted to body masks is) is grown by the
    median offset of registration's body edges, to about the animal's own width."""
    from flytrack.shape_fit import grow_body, match_body_to_edges

    rec, targets, truth, true_shape = _first_frame(tmp_path, seed=8, noise=0.004)
    thin = grow_body(true_shape, -0.03)  # 30 um thinner and shorter: about 1 px here
    grown, px = match_body_to_edges(thin, truth, rec.cameras, targets)
    assert px > 0.3  # the edges lie outside the thinned body
    width = lambda sh: float(np.mean(np.asarray(sh.body_radius)[1:-1]))  # noqa: E731
    assert abs(width(grown) - width(true_shape)) < 0.4 * abs(width(thin) - width(true_shape))
    assert abs(grown.length - true_shape.length) < 0.5 * abs(thin.length - true_shape.length)


def test_the_residual_limit_grows_with_the_fly_in_pixels():
    """The body's length in pixels (what the residual limit scales with) is the length over
    the pixel's size at the body's depth, and doubles with the focal length."""
    from flytrack.autoinit import _length_px
    from flytrack.camera import Camera
    from flytrack.model import make_state

    K = np.array([[800.0, 0, 256], [0, 800.0, 256], [0, 0, 1]])
    cam = Camera(K, np.eye(3), np.array([0.0, 0.0, 100.0]), 512, 512, "c")
    q = np.array([0.0, 0.0, 0.0, 1.0])
    x = make_state(np.array([1.0, 0.0, 20.0]), q, q, q)  # 120 mm in front of the camera
    shape = FlyShape()
    # (off the axis by 1 in 120, the projection's local scale is larger by 3.5e-5)
    assert _length_px(shape, x, [cam]) == pytest.approx(shape.length * 800.0 / 120.0, rel=1e-4)
    big = Camera(K * [[2], [2], [1]], np.eye(3), np.array([0.0, 0.0, 100.0]), 1024, 1024, "b")
    assert _length_px(shape, x, [cam, big]) == pytest.approx(1.5 * _length_px(shape, x, [cam]),
                                                             rel=1e-4)
