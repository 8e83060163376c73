"""The tracker: registration, constraints, filter, motion prior, end to end."""

from __future__ import annotations

import json
import shutil
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from flytrack.constraints import roll_asymmetry, roll_symmetry
from flytrack.errors import RecordingError
from flytrack.filter import FilterConfig, update
from flytrack.init import registration_model, triangulate_init_points
from flytrack.io import load_recording
from flytrack.kinematics import body_quaternion, wing_angles, wing_quaternion
from flytrack.model import FlyModel, FlyShape, body_turn_deg, make_state, wing_turn_deg
from flytrack.prior import (
    MotionDatabase,
    OwnWingbeats,
    constant_velocity,
    default_database,
    read_pose_csv,
)
from flytrack.register import frame_targets, register, residuals
from flytrack.span_search import SpanSearchConfig
from flytrack.synth import SynthConfig, make_trajectory, synthesize
from flytrack.track import (
    TrackConfig,
    TrackResult,
    clicked_axis_turn,
    track_recording,
    turn_body_frame,
)

from helpers import model_fly_recording

MODEL = FlyModel()


@pytest.fixture(scope="module")
def clean_recording(tmp_path_factory):
    """Noise-free, unblurred frames: registration at the truth must be near exact."""
    out = tmp_path_factory.mktemp("clean") / "rec"
    synthesize(out, SynthConfig(fly="model", frames=12, size=320, fly_px=80.0, seed=31, noise=0.0,
                                motion_blur=False, defocus=False, masks=False))
    return out


@pytest.fixture(scope="module")
def flight_recording(tmp_path_factory):
    return model_fly_recording(tmp_path_factory, "flight", frames=48, size=320, fly_px=80.0,
                               seed=32)


def _targets(rec, k):
    return frame_targets(rec, k, search_px=10.0)


def _at_frame(rec_dir, k):
    """A recording, the registration model, frame k's targets and its true state."""
    rec = load_recording(rec_dir)
    truth = read_pose_csv(rec_dir / "truth.csv")
    return rec, registration_model(FlyShape()), _targets(rec, k), truth[k]


def test_registration_at_the_true_pose_has_subpixel_residuals(clean_recording):
    rec = load_recording(clean_recording)
    truth = read_pose_csv(clean_recording / "truth.csv")
    model = registration_model(FlyShape())
    for k in (0, 11):
        corr = register(model, truth[k], rec.cameras, _targets(rec, k))
        assert len(corr) > 300
        assert np.all(corr.per_camera(3) > 50)
        assert set(np.unique(corr.group)) == {0, 1, 2}
        r = np.linalg.norm(residuals(model, truth[k][None], corr)[0], axis=1) / corr.mm_per_px
        assert np.median(r) < 0.5


def test_update_converges_back_from_a_perturbed_pose(clean_recording):
    rec, model, targets, x_true = _at_frame(clean_recording, 5)
    rng = np.random.default_rng(0)
    x0 = x_true.copy()
    x0[:3] += rng.normal(size=3) / np.sqrt(3) * 0.1  # 0.1 mm
    for s in (slice(3, 7), slice(7, 11), slice(11, 15)):  # each rotation off by 5 deg
        axis = rng.normal(size=3)
        dq = Rotation.from_rotvec(np.deg2rad(5) * axis / np.linalg.norm(axis))
        x0[s] = (dq * Rotation.from_quat(x_true[s])).as_quat()
    sig = np.r_[np.full(3, 0.1), np.full(4, np.deg2rad(5) / 2), np.full(8, np.deg2rad(5) / 2)]
    P = np.diag(sig**2)
    res = update(model, x0, P, lambda x: register(model, x, rec.cameras, targets),
                 FilterConfig(iterations=10, full_every=1))
    assert np.linalg.norm(res.x[:3] - x_true[:3]) < 0.02
    for s in (slice(3, 7), slice(7, 11), slice(11, 15)):
        err = (Rotation.from_quat(res.x[s]) * Rotation.from_quat(x_true[s]).inv()).magnitude()
        assert np.rad2deg(err) < 2.5  # (1.5 on the sinusoidal wingbeats of before)
    assert res.residual_px < 0.8


def _symmetric_pose(roll_deg, stroke, dev, psi):
    qb = body_quaternion(0.3, np.deg2rad(20), np.deg2rad(roll_deg))
    ql = wing_quaternion(np.deg2rad(stroke), np.deg2rad(dev), np.deg2rad(psi), "left_wing")
    qr = wing_quaternion(np.deg2rad(stroke), np.deg2rad(dev), np.deg2rad(psi), "right_wing")
    return make_state([1.0, 2.0, 3.0], qb, ql, qr)


@given(st.floats(-60, 60), st.floats(-60, 60), st.floats(-30, 30), st.floats(10, 170))
def test_roll_constraint_leaves_a_symmetric_pose_unchanged(roll, stroke, dev, psi):
    p = _symmetric_pose(roll, stroke, dev, psi)
    assert abs(roll_asymmetry(p)) < 1e-9
    q = roll_symmetry(p, MODEL)
    for s in (slice(3, 7), slice(7, 11), slice(11, 15)):
        assert abs(abs(q[s] @ p[s]) - 1.0) < 1e-9
    assert np.allclose(q[:3], p[:3])


@given(st.floats(-40, 40), st.floats(-50, 50), st.floats(-20, 20))
@example(extra_roll=1.0, stroke=-39.0, dev=-14.0)  # once found 0.2503 deg back, at 1 deg
def test_roll_constraint_restores_the_symmetry_of_a_rolled_pose(extra_roll, stroke, dev):
    p = _symmetric_pose(0.0, stroke, dev, 60.0)
    # roll the body but keep the wings where they are in the world: an asymmetric estimate
    rolled = p.copy()
    Rb = Rotation.from_quat(p[3:7])
    dR = Rotation.from_rotvec([np.deg2rad(extra_roll), 0, 0])
    rolled[3:7] = (Rb * dR).as_quat()
    for s in (slice(7, 11), slice(11, 15)):
        rolled[s] = (dR.inv() * Rotation.from_quat(p[s])).as_quat()
    assert abs(np.rad2deg(roll_asymmetry(rolled)) + extra_roll) < 1e-6 or abs(extra_roll) < 1e-9
    q = roll_symmetry(rolled, MODEL)
    # A6 re-solves the wings about hinges that moved with the roll, so the symmetry after
    # one projection is close, not exact
    assert abs(np.rad2deg(roll_asymmetry(q))) < 0.1 * abs(extra_roll) + 1e-6
    # back to (nearly) the symmetric body roll, wing tips near where they were in the world
    err = (Rotation.from_quat(q[3:7]) * Rb.inv()).magnitude()
    assert np.rad2deg(err) < 0.3 * abs(extra_roll) + 1e-6
    tips = MODEL.landmarks(q)["left_tip"], MODEL.landmarks(rolled)["left_tip"]
    assert np.linalg.norm(tips[0] - tips[1]) < 0.2 * MODEL.shape.wing_length


def _trajectory_at(freq, seed):
    traj = make_trajectory("voluntary", 0.06, np.random.default_rng(seed))
    traj.params.update(freq_start=freq, freq_end=freq, freq_drift=0.0, t_flap=0.0,
                       t_jump=0.0)
    return traj


def test_motion_prior_is_velocity_invariant():
    fps = 6000.0
    t = np.arange(360) / fps
    db = MotionDatabase([_trajectory_at(220.0, 41).poses(t)])
    test = _trajectory_at(275.0, 41).poses(t)  # the same kinematics, 25 % faster
    e_prior, e_cv, used = [], [], 0
    for k in range(40, 350):
        pred, u = db.predict(test[k - 5:k])
        used += u
        cv = constant_velocity(test[k - 2], test[k - 1])
        for s in (slice(7, 11), slice(11, 15)):
            e_prior.append((Rotation.from_quat(pred[s]).inv() * Rotation.from_quat(test[k, s]))
                           .magnitude())
            e_cv.append((Rotation.from_quat(cv[s]).inv() * Rotation.from_quat(test[k, s]))
                        .magnitude())
    assert used > 250
    assert np.mean(e_prior) < 0.5 * np.mean(e_cv)
    # the scale found is the frequency ratio
    assert db.match(test[200:205])[1] == pytest.approx(220.0 / 275.0, rel=0.06)


def test_a_database_played_backwards_predicts_motion_run_backwards():
    seq = make_trajectory("voluntary", 0.06, np.random.default_rng(5)).poses(
        np.arange(300) / 6000.0)
    db = MotionDatabase([seq], scales=[1.0], m=4)
    back = db.reversed()
    assert (back.m, back.match_on, back.max_cost) == (db.m, db.match_on, db.max_cost)
    rev = seq[::-1]
    errs = []
    for k in (60, 110, 170):
        hist, nxt = rev[k - db.m:k], rev[k]
        pred_b, used = back.predict(hist)
        assert used
        errs.append((wing_turn_deg(pred_b, nxt), wing_turn_deg(db.predict(hist)[0], nxt)))
    assert all(b < 0.5 for b, _ in errs)
    assert sum(f for _, f in errs) > 3 * sum(b for b, _ in errs)
    # made once, and handed out reset: a pass that used it leaves nothing to the next
    back.match(rev[100 - db.m:100])
    assert back._near is not None
    again = db.reversed()
    assert again is back and again._near is None and again._calls == 0


def _wing_error_deg(a, b):
    return max(np.rad2deg((Rotation.from_quat(a[s]).inv() * Rotation.from_quat(b[s]))
                          .magnitude()) for s in (slice(7, 11), slice(11, 15)))


@pytest.mark.parametrize("fps", [3000.0, 6000.0])
def test_own_wingbeats_foresee_a_wingbeat_the_database_does_not_know(fps):
    # a fly whose wingbeat (250 Hz, its own rotation) is not the database's, filmed slowly
    traj = _trajectory_at(250.0, 43)
    poses = traj.poses(np.arange(int(0.03 * fps)) / fps)
    own = OwnWingbeats(fps)
    db = default_database()
    e_own, e_db, e_cv = [], [], []
    for k in range(own.min, len(poses)):
        pred = own.predict(list(poses[:k]))
        assert pred is not None and pred.shape == (15,)
        db.reset()
        e_own.append(_wing_error_deg(pred, poses[k]))
        e_db.append(_wing_error_deg(db.predict(poses[k - db.m:k])[0], poses[k]))
        e_cv.append(_wing_error_deg(constant_velocity(poses[k - 2], poses[k - 1]), poses[k]))
    assert np.median(e_own) < 0.5 * np.median(e_cv)
    assert np.median(e_own) < np.median(e_db)
    assert np.percentile(e_own, 90) < 0.5 * np.percentile(e_cv, 90)
    # the body is carried on at constant velocity
    k = len(poses) - 1
    pred = own.predict(list(poses[:k]))
    np.testing.assert_allclose(pred[:7], constant_velocity(poses[k - 2], poses[k - 1])[:7])


def test_own_wingbeats_repeat_an_exactly_periodic_beat():
    # a beat of exactly 24 frames: the frame one beat before says where the wing goes
    fps, period = 6000.0, 24
    traj = _trajectory_at(fps / period, 44)
    poses = traj.poses(np.arange(120) / fps)
    own = OwnWingbeats(fps, scales=(1.0,))
    for k in (60, 87, 119):
        assert _wing_error_deg(own.predict(list(poses[:k])), poses[k]) < 1e-6


def test_own_wingbeats_say_nothing_too_early_or_of_still_wings():
    fps = 6000.0
    traj = _trajectory_at(220.0, 45)
    poses = traj.poses(np.arange(120) / fps)
    own = OwnWingbeats(fps)
    assert own.predict(list(poses[:own.min - 1])) is None
    assert own.predict(list(poses[:own.min])) is not None
    still = np.repeat(poses[50:51], 60, axis=0)
    assert own.predict(list(still)) is None
    # a history unlike anything before it (the left wing's span reversed in the last
    # frames) matches nothing within the cost limit
    odd = poses[:60].copy()
    odd[-5:, 7:11] = (Rotation.from_euler("z", 180, degrees=True)
                      * Rotation.from_quat(odd[-5:, 7:11])).as_quat()
    assert own.predict(list(poses[:60])) is not None
    assert own.predict(list(odd)) is None


def test_default_database_loads_and_predicts():
    db = default_database()
    assert len(db) == 3
    traj = make_trajectory("voluntary", 0.02, np.random.default_rng(3))
    poses = traj.poses(np.arange(120) / 6000.0)
    pred, used = db.predict(poses[90:95])
    assert used and pred.shape == (15,)


def test_tracks_a_short_flight(flight_recording):
    rec = load_recording(flight_recording)
    truth = read_pose_csv(flight_recording / "truth.csv")
    result = track_recording(rec, prior=default_database())
    assert result.n == 48 and result.message == ""
    assert "both ways" in result.timing  # tracked backwards as well, by default
    assert sum(s == "ok" for s in result.status) >= 45
    assert np.nanmedian(result.residual_px) < 1.0
    for sl, side in ((slice(7, 11), "left_wing"), (slice(11, 15), "right_wing")):
        est = np.rad2deg(wing_angles(result.state[:, sl], side))
        tru = np.rad2deg(wing_angles(truth[:, sl], side))
        # stroke position (3.0 on the sinusoidal wingbeats of before, which rotated slower)
        assert np.sqrt(np.mean((est[:, 0] - tru[:, 0]) ** 2)) < 4.0
    assert np.linalg.norm(result.state[:, :3] - truth[:, :3], axis=1).max() < 0.1


def test_init_point_errors(flight_recording, tmp_path):
    rec = load_recording(flight_recording)
    pts = {k: v.copy() for k, v in rec.init_points.items()}
    pts["left_tip"][1:] = np.nan
    with pytest.raises(RecordingError, match="point 'left_tip' is in 1 view; expected two"):
        triangulate_init_points(rec.cameras, pts)
    pts = {k: v.copy() for k, v in rec.init_points.items()}
    pts["head"][0] += [40.0, -25.0]
    with pytest.raises(RecordingError, match="point 'head' does not triangulate"):
        triangulate_init_points(rec.cameras, pts)


def test_the_body_turn_is_not_carried_on_where_the_fly_is_seen_too_little(flight_recording,
                                                                          monkeypatch,
                                                                          tmp_path):
    from dataclasses import replace as with_fields

    import flytrack.track as T

    rec, model, _, truth = _at_frame(flight_recording, 20)
    cams = rec.cameras
    # the same cameras with an image too small to hold the fly: it is not whole in them
    tiny = [with_fields(c, width=8, height=8) for c in cams]
    cfg = TrackConfig()
    assert not T._seen_too_little(model, truth, cams, cfg)
    assert not T._seen_too_little(model, truth, [tiny[0]] + cams[1:], cfg)  # one view cuts it
    assert T._seen_too_little(model, truth, tiny[:2] + cams[2:], cfg)  # two do
    assert not T._seen_too_little(model, truth, tiny, replace(cfg, hold_body_views_cut=None))
    assert not T._seen_too_little(model, truth, tiny, replace(cfg, hold_body_views_cut=3))
    # where it is held, the prediction's body is the last frame's, and the fit still follows
    # the body's turn from the images (an escape; here every frame is taken as seen too
    # little)
    rec_dir = tmp_path / "escape"
    synthesize(rec_dir, SynthConfig(fly="model", masks=False, scenario="escape", frames=40,
                                    size=320, fly_px=80.0, seed=32))
    predicted, held = [], []
    real_update = T.update

    def spy(model, x_pred, *a, **kw):
        predicted.append(np.array(x_pred[3:7]))
        return real_update(model, x_pred, *a, **kw)

    monkeypatch.setattr(T, "update", spy)
    monkeypatch.setattr(T, "_seen_too_little", lambda *a: held.append(1) or True)
    one = replace(TrackConfig(), both_ways=False, click_axis_max_deg=None,
                  span_search=SpanSearchConfig(enabled=False))
    out = track_recording(load_recording(rec_dir), config=one)
    assert len(held) >= out.n - 1  # (frames the wings' outline fit tracks again count twice)
    true = read_pose_csv(rec_dir / "truth.csv")
    assert body_turn_deg(true[0], true[-1]) > 10
    err = np.array([body_turn_deg(out.state[i], true[i]) for i in range(out.n)])
    assert err.max() < 10 and err[-10:].mean() < 5
    # each frame's prediction starts from the body of the frame before, not turned on
    for k in range(1, out.n):
        q = out.state[k - 1, 3:7]
        assert min(min(np.abs(p - q).max(), np.abs(p + q).max()) for p in predicted) < 1e-12


def test_a_fly_that_leaves_the_view_is_predicted_not_fitted(flight_recording, tmp_path):
    rec_dir = tmp_path / "rec"
    shutil.copytree(flight_recording, rec_dir)
    for cam in ("cam1", "cam2", "cam3"):  # the fly gone from frame 30 on
        for k in range(30, 48):
            shutil.copy(rec_dir / f"{cam}_background.png", rec_dir / cam / f"{k:06d}.png")
    rec = load_recording(rec_dir)
    result = track_recording(rec, frames=range(0, 44), config=TrackConfig(max_predicted=5))
    assert result.status[29] in ("ok", "poor_fit")  # fitted
    assert set(result.status[30:35]) == {"predicted"}
    assert set(result.status[35:]) == {"lost"}
    assert np.all(np.isfinite(result.state))


def test_a_corrupt_frame_ends_tracking_and_keeps_what_was_done(flight_recording, tmp_path):
    rec_dir = tmp_path / "rec"
    shutil.copytree(flight_recording, rec_dir)
    (rec_dir / "cam2" / "000010.png").write_bytes(b"broken")
    rec = load_recording(rec_dir)
    result = track_recording(rec, frames=range(0, 20))
    assert result.n == 10 and "000010.png" in result.message


def test_pose_files_with_missing_columns_or_text_are_refused(tmp_path):
    p = tmp_path / "pose.csv"
    p.write_text("frame,x,y,z\n0,1,2,3\n")
    with pytest.raises(RecordingError, match="missing column 'qb_x'; a pose file needs"):
        read_pose_csv(p)
    cols = "x,y,z,qb_x,qb_y,qb_z,qb_w,qlw_x,qlw_y,qlw_z,qlw_w,qrw_x,qrw_y,qrw_z,qrw_w"
    p.write_text(cols + "\n" + ",".join(["1"] * 14 + ["abc"]) + "\n")
    with pytest.raises(RecordingError, match="line 2: expected numbers in the pose file"):
        read_pose_csv(p)
    p.write_text(cols + "\n" + ",".join(["0"] * 6 + ["1"] + ["0"] * 3 + ["1"] + ["0"] * 3
                                        + ["1"]) + "\n" + ",".join([""] * 15) + "\n")
    states = read_pose_csv(p)
    assert states.shape == (2, 15) and np.all(np.isnan(states[1]))


def test_pose_from_degenerate_points_is_refused():
    from flytrack.init import pose_from_landmarks

    X = {"head": np.array([1.0, 0, 0]), "tail": np.array([-1.0, 0, 0]),
         "left_hinge": np.array([0.3, -0.3, 0]), "right_hinge": np.array([0.3, 0.3, 0]),
         "left_tip": np.array([0.3, -2.5, 0]), "right_tip": np.array([0.3, 2.5, 0])}
    x, shape = pose_from_landmarks(X)
    assert shape.length == pytest.approx(2.0)
    with pytest.raises(RecordingError, match="head and tail coincide"):
        pose_from_landmarks({**X, "tail": X["head"]})
    with pytest.raises(RecordingError, match="hinges lie on the body axis"):
        pose_from_landmarks({**X, "left_hinge": np.array([0.2, 0, 0]),
                             "right_hinge": np.array([0.5, 0, 0])})
    with pytest.raises(RecordingError, match="right_hinge and right_tip coincide"):
        pose_from_landmarks({**X, "right_tip": X["right_hinge"]})


def test_a_recording_without_init_points_is_initialized_from_its_images(flight_recording, tmp_path):
    rec_dir = tmp_path / "rec"
    shutil.copytree(flight_recording, rec_dir)
    toml = rec_dir / "recording.toml"
    toml.write_text(toml.read_text().replace('init_points = "init_points.csv"\n', ""))
    rec = load_recording(rec_dir)
    truth = read_pose_csv(rec_dir / "truth.csv")
    result = track_recording(rec, frames=range(0, 4))  # initialized from the images
    x = result.state[0]
    body = (Rotation.from_quat(x[3:7]).inv() * Rotation.from_quat(truth[0, 3:7])).magnitude()
    assert np.rad2deg(body) < 5
    for s in (slice(7, 11), slice(11, 15)):
        err = (Rotation.from_quat(x[s]).inv() * Rotation.from_quat(truth[0, s])).magnitude()
        assert np.rad2deg(err) < 15
    assert all(st == "ok" for st in result.status)
    # an empty first frame: the failure is said, not a silent wrong start
    for cam in ("cam1", "cam2", "cam3"):
        bg = rec_dir / f"{cam}_background.png"
        shutil.copy(bg, rec_dir / cam / "000000.png")
    with pytest.raises(RecordingError, match="automatic initialization"):
        track_recording(load_recording(rec_dir), frames=range(0, 2))


def test_motion_database_input_checks():
    from flytrack.errors import InputError

    with pytest.raises(InputError, match="history length m >= 2"):
        MotionDatabase([], m=1)
    with pytest.raises(InputError, match=r"pose sequences of shape \(N, 15\)"):
        MotionDatabase([np.zeros((10, 14))])
    db = MotionDatabase([])
    with pytest.raises(InputError, match="at least 2 states"):
        db.predict(np.zeros((1, 15)))
    assert db.match(np.zeros((5, 15))) is None


def test_prior_matches_wings_whose_rotation_about_the_span_is_off():
    fps = 6000.0
    t = np.arange(360) / fps
    db_span = MotionDatabase([_trajectory_at(220.0, 43).poses(t)])
    db_quat = MotionDatabase([_trajectory_at(220.0, 43).poses(t)], match_on="quaternion")
    test = _trajectory_at(240.0, 43).poses(t)
    hist = test[195:200].copy()
    for s, side in ((slice(7, 11), "left_wing"), (slice(11, 15), "right_wing")):
        a = wing_angles(hist[:, s], side)  # the tracker got the rotation 40 deg wrong
        hist[:, s] = wing_quaternion(a[:, 0], a[:, 1], a[:, 2] + np.deg2rad(40), side)
    assert db_span.match(hist)[0] < db_span.max_cost < db_quat.match(hist)[0]
    pred, used = db_span.predict(hist)
    assert used
    for s, side in ((slice(7, 11), "left_wing"), (slice(11, 15), "right_wing")):
        st_pred = wing_angles(pred[s], side)[0]
        st_true = wing_angles(test[200, s], side)[0]
        st_cv = wing_angles(constant_velocity(hist[-2], hist[-1])[s], side)[0]
        assert abs(st_pred - st_true) < abs(st_cv - st_true)
    with pytest.raises(Exception, match="match_on"):
        MotionDatabase([test], match_on="euler")


def test_a_lost_wing_is_detected_and_found_again(clean_recording):
    from flytrack.track import _recover_wings

    rec, model, targets, x_true = _at_frame(clean_recording, 8)
    a = wing_angles(x_true[7:11], "left_wing")
    x_bad = x_true.copy()  # the left wing 70 deg off in stroke: locked onto nothing
    x_bad[7:11] = wing_quaternion(a[0] + np.deg2rad(70) * (1 if a[0] < 0 else -1), a[1],
                                  a[2], "left_wing")
    P = np.diag(np.r_[np.full(3, 0.01), np.full(4, 0.01), np.full(8, 0.05)] ** 2)
    cfg = TrackConfig()

    def correspond(x):
        return register(model, x, rec.cameras, targets, cfg.register)

    upd = update(model, x_bad, P, correspond, replace(cfg.filter, iterations=3))
    err0 = abs(wing_angles(upd.x[7:11], "left_wing")[0] - a[0])
    assert np.rad2deg(err0) > 30  # the filter alone does not come back
    found, lost, _ = _recover_wings(model, upd, x_bad, P, rec.cameras, targets, correspond,
                                    None, cfg)
    assert lost == ["left_wing"]
    err = abs(wing_angles(found.x[7:11], "left_wing")[0] - a[0])
    assert np.rad2deg(err) < 5
    # a wing where it should be is left alone
    good = update(model, x_true, P, correspond, replace(cfg.filter, iterations=2))
    assert _recover_wings(model, good, x_true, P, rec.cameras, targets, correspond, None,
                          cfg)[1] == []


def test_a_lost_wing_in_two_views_is_found_again_against_a_confident_prediction(
        clean_recording):
    """Seen by two views, tracking, the prediction confident (a small covariance): a wing
    it lost 90 deg away is fitted from where the search found it, not pulled back towards
    the prediction by the few edges two views give (17 deg off when it was held to it),
    and the rest of the pose is left where it was."""
    from flytrack.track import _recover_wings

    cfg = TrackConfig()
    P = np.diag(np.r_[np.full(3, 0.005), np.full(4, 0.005), np.full(8, 0.01)] ** 2)
    for k, side, sl in ((3, "left_wing", slice(7, 11)), (8, "right_wing", slice(11, 15))):
        rec, model, targets, x_true = _at_frame(clean_recording, k)
        targets = [targets[0], targets[1], None]  # the third camera sees nothing

        def correspond(x, targets=targets, model=model, rec=rec):
            return register(model, x, rec.cameras, targets, cfg.register)

        a = wing_angles(x_true[sl], side)
        x_bad = x_true.copy()
        x_bad[sl] = wing_quaternion(a[0] + np.deg2rad(90) * (1 if a[0] < 0 else -1), a[1],
                                    a[2], side)
        upd = update(model, x_bad, P, correspond, replace(cfg.filter, iterations=3))
        found, lost, _ = _recover_wings(model, upd, x_bad, P, rec.cameras, targets,
                                        correspond, None, cfg)
        assert lost == [side]
        assert np.rad2deg(abs(wing_angles(found.x[sl], side)[0] - a[0])) < 5.0
        assert body_turn_deg(found.x, x_true) < 2.5
        # and the other wing, where it was, stays there
        other = found.x.copy()
        other[sl] = x_true[sl]
        assert wing_turn_deg(other, x_true) < 4.0


@given(st.floats(10, 60), st.floats(-40, 40), st.floats(-20, 20))
def test_bounded_roll_symmetry_moves_the_roll_by_at_most_the_bound(extra, stroke, dev):
    x = _symmetric_pose(0.0, stroke, dev, 60.0)
    rolled = x.copy()  # the body rolled, the wings kept in place in the world: asymmetric
    qb = Rotation.from_quat(x[3:7]) * Rotation.from_rotvec([np.deg2rad(extra), 0, 0])
    rolled[3:7] = qb.as_quat()
    bound = np.deg2rad(2.0)
    out = roll_symmetry(rolled, MODEL, max_roll=bound, passes=1)
    turn = (Rotation.from_quat(out[3:7]).inv() * Rotation.from_quat(rolled[3:7])).magnitude()
    assert turn <= bound + 1e-9
    assert abs(roll_asymmetry(out)) < abs(roll_asymmetry(rolled)) or abs(
        roll_asymmetry(rolled)) < 1e-9


def test_refining_by_search_tracks_like_refining_by_rendering(flight_recording):
    rec = load_recording(flight_recording)
    truth = read_pose_csv(flight_recording / "truth.csv")
    res = track_recording(rec, frames=range(0, 24), prior=default_database(),
                          config=TrackConfig(refine_by_search=True))
    for sl, side in ((slice(7, 11), "left_wing"), (slice(11, 15), "right_wing")):
        est = np.rad2deg(wing_angles(res.state[:, sl], side))
        tru = np.rad2deg(wing_angles(truth[:24, sl], side))
        assert np.sqrt(np.mean((est[:, 0] - tru[:, 0]) ** 2)) < 3.0
    assert all(s == "ok" for s in res.status)


@pytest.mark.parametrize("process", [True, False])
def test_frames_segmented_ahead_track_as_frames_segmented_in_turn(flight_recording, process):
    """The reader threads and the segmenting process (or thread) change nothing but speed:
    same order, same segmenter history, the same poses to the last bit."""
    rec = load_recording(flight_recording)
    a = track_recording(rec, frames=range(0, 10), config=TrackConfig(read_workers=0))
    b = track_recording(load_recording(flight_recording), frames=range(0, 10),
                        config=TrackConfig(read_workers=2, segment_process=process))
    assert list(a.frames) == list(b.frames) == list(range(10))
    np.testing.assert_array_equal(a.state, b.state)
    assert b.timing["segment"] > 0


@pytest.mark.parametrize("process", [True, False])
def test_a_corrupt_frame_read_ahead_keeps_the_frames_before_it(flight_recording, tmp_path,
                                                               process):
    rec_dir = tmp_path / "rec"
    shutil.copytree(flight_recording, rec_dir)
    (rec_dir / "cam3" / "000006.png").write_bytes(b"broken")
    rec = load_recording(rec_dir)
    result = track_recording(rec, frames=range(0, 12),
                             config=TrackConfig(read_workers=2, segment_process=process))
    assert result.n == 6 and "000006.png" in result.message


@given(st.integers(0, 10_000), st.booleans())
def test_the_window_search_finds_the_brute_force_best_window(seed, quaternion):
    from flytrack.kernels import best_window

    rng = np.random.default_rng(seed)
    N, m = 40, 4
    f = rng.normal(size=(2, N, 4 if quaternion else 3))
    f /= np.linalg.norm(f, axis=2, keepdims=True)
    h = rng.normal(size=(2, m, f.shape[2]))
    h /= np.linalg.norm(h, axis=2, keepdims=True)
    valid = rng.random(N) < 0.7
    rows = np.sort(rng.choice(N, 25, replace=False)).astype(np.int64)

    def dist(a, b):
        d = a @ b
        return np.sqrt(max(2 - 2 * abs(d), 0)) if quaternion else 0.5 * np.sqrt(max(2 - 2 * d, 0))

    costs = [sum(dist(f[w, rows[j - m + 1 + i]], h[w, i]) for i in range(m) for w in range(2))
             if valid[rows[j]] else np.inf for j in range(m - 1, len(rows))]
    j, cost = best_window(f[0], f[1], h[0], h[1], rows, valid, quaternion)
    if np.all(np.isinf(costs)):
        assert j == -1
    else:
        assert j == m - 1 + int(np.argmin(costs))
        assert cost == pytest.approx(min(costs), rel=1e-12)


def _body_turned_fit(rec_dir, targets, turn_wing=False):
    """Frame 5's true state, a fit from it with the body turned 25 deg in one frame (and the
    left wing 20 deg, with ``turn_wing``), its covariance, correspondence and filter config."""
    from scipy.spatial.transform import Rotation

    from flytrack.filter import FilterConfig, update

    rec, model, own, x_true = _at_frame(rec_dir, 5)
    targets = own if targets is None else targets(own)
    bad = x_true.copy()
    bad[3:7] = (Rotation.from_quat(x_true[3:7]) * Rotation.from_euler("x", 25, degrees=True)
                ).as_quat()
    if turn_wing:
        bad[7:11] = (Rotation.from_quat(x_true[7:11])
                     * Rotation.from_euler("y", 20, degrees=True)).as_quat()
    P = np.diag(np.r_[np.full(3, 0.01), np.full(4, 0.003), np.full(8, 0.02)] ** 2)

    def correspond(x):
        return register(model, x, rec.cameras, targets)

    cfg = FilterConfig(iterations=3, full_every=1)
    return model, x_true, bad, P, correspond, cfg, update(model, bad, P, correspond, cfg,
                                                            x_start=bad)


def test_a_fit_that_turns_the_body_faster_than_a_fly_is_bounded(clean_recording):
    """A body turned 25 deg in one frame (a wing dragging it) is fitted again with the wings
    kept from moving the body, and ends within the rate limit of the previous frame."""
    from flytrack.model import body_turn_deg
    from flytrack.track import _limit_body_rate

    model, x_true, bad, P, correspond, cfg, upd = _body_turned_fit(clean_recording, None)
    prev = x_true.copy()
    assert body_turn_deg(prev, upd.x) > 10  # the fit alone cannot undo 25 deg in a frame
    dt = 1 / 6000.0
    out, slowed = _limit_body_rate(model, upd, bad, P, prev, dt, correspond, None, cfg, 3.0e4)
    assert slowed and body_turn_deg(prev, out.x) <= 3.0e4 * dt + 1e-6
    # a fit within the limit is left as it is
    same, slowed = _limit_body_rate(model, out, prev, P, prev, dt, correspond, None, cfg, 3.0e4)
    assert not slowed and same is out


def test_in_two_views_a_bounded_body_keeps_its_wings_or_with_two_cameras_is_fitted_again(
        clean_recording):
    """Seen by two of three cameras (the fly has left a view), a body turned faster than
    the bound has its turn bounded and its wings kept as the fit left them; with only two
    cameras the bounded state is fitted again, the wings closer to the truth."""
    import copy

    from scipy.spatial.transform import Rotation

    from flytrack.model import body_turn_deg
    from flytrack.track import _bound_two_views

    def two_views(targets):
        return [*targets[:2], None]

    model, x_true, bad, P, correspond, cfg, upd = _body_turned_fit(clean_recording, two_views,
                                                                   turn_wing=True)

    def world(x, s):  # a wing's orientation in the world
        return Rotation.from_quat(x[3:7]) * Rotation.from_quat(x[s])

    def wing_error(x):  # each wing's turn from the truth in the world, deg
        return [np.degrees((world(x, s).inv() * world(x_true, s)).magnitude())
                for s in (slice(7, 11), slice(11, 15))]

    assert body_turn_deg(x_true, upd.x) > 10
    kept = _bound_two_views(model, copy.deepcopy(upd), P, x_true, 5.0, 3, correspond, None,
                            cfg)
    assert body_turn_deg(x_true, kept.x) <= 5.0 + 1e-6
    assert np.array_equal(kept.x[7:], upd.x[7:])
    fitted = _bound_two_views(model, copy.deepcopy(upd), P, x_true, 5.0, 2, correspond, None,
                              cfg)
    assert body_turn_deg(x_true, fitted.x) <= 5.0 + 1e-6
    assert np.mean(wing_error(fitted.x)) < np.mean(wing_error(kept.x)) - 2.0

@given(st.integers(0, 2**32 - 1), st.floats(0.5, 20.0))
def test_a_bounded_turn_goes_as_far_as_its_bound_allows(seed, limit):
    """A turn is bounded to its limit (to a rounding error: over it in about half of such
    cases, which is why a frame bounded in two views is not bounded again), the rest of the
    state left as it is."""
    from flytrack.model import body_turn_deg
    from flytrack.track import _bounded_turn

    rng = np.random.default_rng(seed)
    prev, x = rng.normal(size=(2, 15))
    for s in (slice(3, 7), slice(7, 11), slice(11, 15)):
        prev[s] /= np.linalg.norm(prev[s])
        x[s] /= np.linalg.norm(x[s])
    turn = body_turn_deg(prev, x)
    out = _bounded_turn(prev, x, limit)
    assert abs(body_turn_deg(prev, out) - min(turn, limit)) < 1e-6
    assert np.array_equal(out[:3], x[:3]) and np.array_equal(out[7:], x[7:])


def test_a_start_the_masks_do_not_give_is_sought_later_and_tracked_back(tmp_path_factory,
                                                                         monkeypatch):
    """Where the first frame's pose cannot be found from the masks (wings folded at a
    take-off), the start is the first frame tried whose pose can, and the frames before it
    are tracked backwards from there: every frame is in the result."""
    import flytrack.track as T
    from flytrack.model import body_turn_deg

    flight = model_fly_recording(tmp_path_factory, "late_start", frames=24, size=256,
                                 fly_px=80.0, seed=12)
    rec = load_recording(flight)
    truth = read_pose_csv(flight / "truth.csv")
    real = T.auto_initialize
    calls = []

    def folded_at_first(cameras, targets, *a, **kw):
        calls.append(1)
        if len(calls) <= 2:  # frames 0 and 5
            raise RecordingError("automatic initialization failed: no pose fits")
        return real(cameras, targets, *a, **kw)

    monkeypatch.setattr(T, "auto_initialize", folded_at_first)
    res = track_recording(rec, frames=range(0, 24), config=TrackConfig(auto_init=True))
    assert len(calls) == 3
    assert list(res.frames) == list(range(24)) and res.started_at == 10
    err = [body_turn_deg(res.state[i], truth[i]) for i in range(24)]
    assert max(err[:10]) < 8, err  # frames 0-9 tracked backwards from frame 10
    # and on from there (a fresh filter): within reach, and flagged where it drifts
    assert max(err) < 25
    assert all(res.status[i] != "ok" for i in range(24) if err[i] > 8)
    # no frame the masks can start from: the first frame's error, and which were tried
    calls.clear()
    monkeypatch.setattr(T, "auto_initialize", lambda *a, **k: (_ for _ in ()).throw(
        RecordingError("automatic initialization failed: no pose fits")))
    with pytest.raises(RecordingError, match=r"no pose fits \(tried frames 0 to 20\)"):
        track_recording(rec, frames=range(0, 24), config=TrackConfig(auto_init=True))


def test_a_wing_turned_about_its_span_is_taken_from_the_backward_pass(flight_recording,
                                                                       monkeypatch):
    from flytrack.recover import check_wings, part_masks
    from flytrack.segment import make_segmenters
    from flytrack.track import _wings_both_ways
    from flytrack.wingflip import flip_result

    rec = load_recording(flight_recording)
    truth = read_pose_csv(flight_recording / "truth.csv")
    prior = default_database()
    # in the model's own body frame, as the passes inside the tracker are, and with the
    # wings as the pass left them (the search about the span comes after both ways)
    # predicted by the database alone: the passes' last frames, where the backward pass
    # starts, are the database's (the own wingbeats, which change them, are tested above)
    cfg = TrackConfig(own_wingbeats=False)
    one = track_recording(rec, prior=prior,
                          config=replace(cfg, both_ways=False, click_axis_max_deg=None,
                                         span_search=SpanSearchConfig(enabled=False)))
    assert "both ways" not in one.timing
    # the left wing turned 60 deg about its span for ten frames, as a pass carries a
    # rotation taken wrong at a reversal through a half-stroke
    bad = one.state.copy()
    a = wing_angles(bad[20:30, 7:11], "left_wing")
    bad[20:30, 7:11] = wing_quaternion(a[:, 0], a[:, 1], a[:, 2] + np.deg2rad(60), "left_wing")
    model = registration_model(one.shape)
    targets = _targets(rec, 25)

    def overlap(x):
        return check_wings(part_masks(model, x, rec.cameras, targets), targets).overlap

    assert overlap(bad[25])["left_wing"] < overlap(one.state[25])["left_wing"]
    both = flip_result(_wings_both_ways(rec, replace(one, state=bad), prior, cfg,
                                        make_segmenters(rec)))  # as the track finishes

    def psi_err(states):
        d = wing_angles(states[:, 7:11], "left_wing")[:, 2] - wing_angles(
            truth[:, 7:11], "left_wing")[:, 2]
        return np.rad2deg(np.abs((d + np.pi) % (2 * np.pi) - np.pi))

    assert np.median(psi_err(bad)[20:30]) > 45
    assert np.median(psi_err(both.state)[20:30]) < 15
    # elsewhere nothing is made worse
    stroke = [np.sqrt(np.mean((wing_angles(x[:, 11:15], "right_wing")[:, 0]
                               - wing_angles(truth[:, 11:15], "right_wing")[:, 0]) ** 2))
              for x in (one.state, both.state)]
    assert stroke[1] < stroke[0] + np.deg2rad(0.5)
    # the backward pass starts where the last long run of ok frames ends, not at an ok
    # frame or two among flagged ones
    import flytrack.track as T

    starts = []
    real = T.track_recording

    def spy(rec, **kw):
        starts.append(kw["frames"][0])
        return real(rec, **kw)

    monkeypatch.setattr(T, "track_recording", spy)
    status = ["ok"] * 44 + ["poor_fit", "poor_fit", "ok", "poor_fit"]
    _wings_both_ways(rec, replace(one, status=status, state=bad), prior, cfg,
                     make_segmenters(rec))
    assert starts == [43]


def _fake_result(states, status, residual, views):
    """A TrackResult of states (N, 15) with the given statuses, residuals (px) and number
    of views (of three) that matched edges per frame."""
    from flytrack.quality import EVIDENCE, PART_STATUS_COLUMNS

    n = len(states)
    parts = {c: list(status) for c in PART_STATUS_COLUMNS}
    corr = (np.arange(3)[None, :] < np.asarray(views)[:, None]).astype(int) * 40
    return TrackResult(
        frames=np.arange(n), fps=6000.0, state=np.asarray(states, float),
        covariance=np.zeros((n, 15, 15)), residual_px=np.asarray(residual, float),
        correspondences=corr, iou=np.full((n, 3), 0.8), status=list(status),
        iterations=np.ones(n, int), used_prior=np.zeros(n, bool), shape=FlyShape(),
        camera_names=["a", "b", "c"], timing={}, part_status=parts,
        evidence={name: np.full(n, np.nan) for name in EVIDENCE})


def _rolled_off(n: int, frames, deg: float):
    """n states of a backward pass (the body moving and pitching on), and a first pass's:
    the same, but at ``frames`` its body rolled ``deg`` off."""
    unit = [0.0, 0.0, 0.0, 1.0]
    back = np.array([make_state([0.01 * k, 0.0, 0.0], Rotation.from_euler(
        "xyz", [0.0, 20.0 + k, 5.0], degrees=True).as_quat(), unit, unit) for k in range(n)])
    fwd = back.copy()
    for k in frames:
        r = Rotation.from_quat(back[k, 3:7]) * Rotation.from_euler("x", deg, degrees=True)
        fwd[k, 3:7] = r.as_quat()
    return back, fwd


def test_the_first_frames_two_views_see_are_taken_whole_from_the_backward_pass():
    from flytrack.track import _start_from_back

    n = 12
    # the first pass's first frames rolled 25 deg off the backward pass's (as from clicks),
    # settling at frame 6 (frame 3 agrees, but is flagged); frame 9 rolled off again
    back_states, fwd_states = _rolled_off(n, (0, 1, 2, 4, 5, 9), 25.0)
    fwd_status = ["poor_fit", "ok", "poor_fit", "poor_fit", "poor_fit", "poor_fit"] + ["ok"] * 6
    fwd_status[9] = "poor_fit"
    fwd_res = np.full(n, 1.0)
    fwd_res[[0, 1, 2, 4, 5, 9]] = 3.0  # frame 3 fits its images better than the backward's
    back_status = ["poor_fit", "ok", "ok", "poor_fit"] + ["ok"] * 8
    back_res = np.full(n, 1.0)
    back_res[3] = 4.0
    views = np.full(n, 2)
    views[5] = 3  # seen by three views: the first pass's pose is kept
    fwd = _fake_result(fwd_states, fwd_status, fwd_res, views)
    back = _fake_result(back_states, back_status, back_res, views)
    out = _start_from_back(fwd, back, TrackConfig(), 2.5)
    # taken: 0 (both flagged, the backward's fits better), 2 and 4 (flagged, the backward's
    # ok) and 1 (both ok, their bodies apart: the backward's fits better); kept: 3 (its own
    # fits better; flagged, it does not end the first frames), 5 (three views), and from 6
    # on, where the two first agree on an ok frame (9 too)
    for k in (0, 1, 2, 4):
        np.testing.assert_array_equal(out.state[k], back_states[k])
        assert out.status[k] == back_status[k]
        assert out.residual_px[k] == back_res[k]
    for k in [3, 5] + list(range(6, n)):
        np.testing.assert_array_equal(out.state[k], fwd_states[k])
        assert out.status[k] == fwd_status[k]
    assert out.part_status["body_status"][2] == "ok"
    # nothing to take: the same result
    assert _start_from_back(back, back, TrackConfig(), 2.5) is back
    # seen by three views throughout: the first pass's frames are all kept
    three = _fake_result(fwd_states, fwd_status, fwd_res, np.full(n, 3))
    assert _start_from_back(three, back, TrackConfig(), 2.5) is three


def test_a_run_where_the_passes_bodies_disagree_is_taken_whole_from_the_backward_pass():
    from flytrack.track import _runs_from_back

    n = 16
    # the first pass's body rolled 20 deg off over frames 3-6 (a wing lost dragged it),
    # then again over 10-12; the backward pass agrees with it elsewhere
    back_states, fwd_states = _rolled_off(n, (3, 4, 5, 6, 10, 11, 12), 20.0)
    fwd_status = ["ok"] * n
    back_status = ["ok"] * n
    for k in (3, 4, 6):  # flagged where it was lost; frame 5 looks right
        fwd_status[k] = "poor_fit"
    back_status[4] = "poor_fit"  # the backward pass flagged less, never where the track is ok
    for k in (10, 11):  # the second run: the backward pass flagged where the track is not
        fwd_status[k] = "poor_fit"
    back_status[12] = "poor_fit"
    ones, views = np.full(n, 1.0), np.full(n, 3)
    fwd = _fake_result(fwd_states, fwd_status, ones, views)
    back = _fake_result(back_states, back_status, ones, views)
    out = _runs_from_back(fwd, back, TrackConfig(), 2.5)
    for k in (3, 4, 5, 6):  # the whole first run, its ok frame 5 too
        np.testing.assert_array_equal(out.state[k], back_states[k])
        assert out.status[k] == back_status[k]
    for k in [0, 1, 2, 7, 8, 9, 10, 11, 12, 13, 14, 15]:
        np.testing.assert_array_equal(out.state[k], fwd_states[k])
        assert out.status[k] == fwd_status[k]
    # a run at the end of the common frames (no frame after it where the two agree) is
    # left as it is, and so is a result where the two agree throughout
    cut = _fake_result(back_states[:6], back_status[:6], ones[:6], views[:6])
    assert _runs_from_back(fwd, cut, TrackConfig(), 2.5).state[3:6].tolist() == \
        fwd_states[3:6].tolist()
    assert _runs_from_back(back, back, TrackConfig(), 2.5) is back


def test_the_backward_pass_starts_after_a_run_of_ok_frames_as_long_in_time_at_any_rate():
    from flytrack.track import _start_run

    cfg = TrackConfig()
    assert _start_run(cfg, 6000.0) == 8
    assert _start_run(cfg, 3000.0) == 4
    assert _start_run(cfg, 500.0) == 3


def test_the_wings_chord_profile_is_fitted_to_the_fly_while_tracking(flight_recording):
    from flytrack.shape_fit import wing_profile

    rec = load_recording(flight_recording)
    true_shape = FlyShape(**json.loads((flight_recording / "synth.json").read_text())["shape"])

    def centroid(shape):  # span fraction of the wing's chord-weighted centroid
        w = np.asarray(shape.wing_outline)
        return float(np.sum(np.abs(w[:, 0]) * w[:, 1]) / np.sum(np.abs(w[:, 0]))
                     / w[:, 1].max())

    start = wing_profile(true_shape, 1.0, -0.5)  # the wing's area moved out toward the tip
    result = track_recording(rec, prior=default_database(), shape=start)
    assert "wing fit" in result.timing
    assert abs(centroid(result.shape) - centroid(true_shape)) < 0.3 * abs(
        centroid(start) - centroid(true_shape))
    kept = track_recording(rec, prior=default_database(), shape=start,
                           config=TrackConfig(fit_wings=False), frames=range(0, 12))
    assert centroid(kept.shape) == pytest.approx(centroid(start), abs=1e-9)


def test_a_backward_pass_that_loses_the_fly_starts_again_from_the_track(flight_recording,
                                                                         monkeypatch):
    import flytrack.track as T
    from flytrack.segment import make_segmenters
    from flytrack.track import _backward_pass, _bodies_agree

    rec = load_recording(flight_recording)
    prior = default_database()
    # the first pass as the backward pass meets it (before the search about the span),
    # predicted by the database alone (as the wings turned about the span above)
    cfg = TrackConfig(own_wingbeats=False)
    one = track_recording(rec, prior=prior,
                          config=replace(cfg, both_ways=False,
                                         span_search=SpanSearchConfig(enabled=False)))
    assert all(s == "ok" for s in one.status[30:])
    # the pass's start, the track's last frame, given a body turned over 90 deg: the pass
    # is lost there at once (it cannot turn the body back faster than a fly can)
    start = one.state.copy()
    start[-1, 3:7] = (Rotation.from_quat(start[-1, 3:7])
                      * Rotation.from_euler("x", 90, degrees=True)).as_quat()
    bad = replace(one, state=start)
    calls = []
    real = T.track_recording

    def spy(rec, **kw):
        calls.append((kw["frames"][0], kw["initial"].copy()))
        return real(rec, **kw)

    monkeypatch.setattr(T, "track_recording", spy)
    length = one.shape.head_tip[0] - one.shape.tail[0]
    back = _backward_pass(rec, bad, one.n - 1, prior, cfg, make_segmenters(rec), length)
    k_last = int(one.frames[-1])
    # lost for four frames (the last one's and three more), then from the track again
    assert [k for k, _ in calls[:2]] == [k_last, k_last - cfg.both_ways_restart]
    assert np.array_equal(calls[1][1], one.state[one.n - 1 - cfg.both_ways_restart])
    assert list(back.frames) == list(one.frames)  # every frame once, in order
    agree = [_bodies_agree(back.state[i], one.state[i], cfg, length) for i in range(one.n)]
    assert not any(agree[-cfg.both_ways_restart:])
    assert np.mean(agree[:-cfg.both_ways_restart]) > 0.9
    # never started again: the pass runs to the first frame from the start
    calls.clear()
    again = _backward_pass(rec, bad, one.n - 1, prior,
                           replace(cfg, both_ways_restart=0), make_segmenters(rec), length)
    assert [k for k, _ in calls] == [k_last]
    assert np.mean([_bodies_agree(again.state[i], one.state[i], cfg, length)
                    for i in range(one.n)]) < np.mean(agree)


def test_a_pass_that_goes_on_from_earlier_frames_does_not_seek_its_start(flight_recording,
                                                                         monkeypatch):
    import flytrack.track as T

    rec = replace(load_recording(flight_recording), init_points=None)  # automatic start
    truth = read_pose_csv(flight_recording / "truth.csv")
    sought = []

    def refuse(rec, frames, *a, **k):
        sought.append(frames[0])
        raise RecordingError("automatic initialization failed: refused by the test")

    monkeypatch.setattr(T, "_auto_start", refuse)
    cfg = TrackConfig(both_ways=False, repair=replace(TrackConfig().repair, enabled=False))
    # the repair's tail pass: tracked on from the frames before it, as the first pass left
    # them, not started again from the masks (which can fail where the fly leaves)
    lead = (truth[14:20], np.diag(np.r_[np.full(3, 1e-4), np.full(12, 1e-3)]), 0)
    on = track_recording(rec, frames=range(20, 30), prior=default_database(), config=cfg,
                         shape=FlyShape(), lead=lead)
    assert sought == [] and list(on.frames) == list(range(20, 30))
    assert np.linalg.norm(on.state[:, :3] - truth[20:30, :3], axis=1).max() < 0.2
    with pytest.raises(RecordingError, match="refused by the test"):
        track_recording(rec, frames=range(20, 30), prior=default_database(), config=cfg)
    assert sought == [20]


@settings(max_examples=40, deadline=None)
@given(st.floats(-12.0, 12.0), st.integers(0, 10_000))
def test_turning_the_body_frame_to_the_clicks_leaves_the_model_where_it_is(beta, seed):
    """The body frame turned to the clicked head-tail line's pitch: every part of the model
    stays where it was in the world, the clicked line takes the model's own pitch in the
    new frame, and the covariance follows the (linear) change of the quaternions."""
    rng = np.random.default_rng(seed)
    x = np.r_[rng.normal(size=3), Rotation.random(3, random_state=seed).as_quat().ravel()]
    shape = FlyShape()
    Rb = Rotation.from_quat(x[3:7])
    d = shape.head_tip - shape.tail
    tail = MODEL.landmarks(x)["tail"]
    head = tail + Rb.apply(Rotation.from_rotvec([0.0, np.deg2rad(beta), 0.0]).apply(d))
    turn = clicked_axis_turn(x, shape, {"head": head, "tail": tail}, 15.0)
    assert turn == pytest.approx(beta, abs=1e-6)
    # a change of the state along the quaternions' unit spheres, and its covariance
    dx = rng.normal(size=15)
    for sl in (slice(3, 7), slice(7, 11), slice(11, 15)):
        dx[sl] -= (dx[sl] @ x[sl]) * x[sl]
    P = np.outer(dx, dx)
    x1, turned, P1 = turn_body_frame(x[None], shape, turn, P[None])
    assert turned.axis_pitch_deg == pytest.approx(-beta, abs=1e-6)
    before, after = MODEL.world_points(x), FlyModel(turned).world_points(x1[0])
    for part in before:
        np.testing.assert_allclose(after[part], before[part], atol=1e-9)
    v = Rotation.from_quat(x1[0, 3:7]).inv().apply(head - tail)
    assert np.degrees(np.arctan2(-v[2], v[0])) == pytest.approx(
        np.degrees(np.arctan2(-d[2], d[0])), abs=1e-6)
    # the covariance maps as the change does: (f(x + e dx) - f(x)) / e, outer
    eps = 1e-7
    v = (turn_body_frame((x + eps * dx)[None], shape, turn)[0][0] - x1[0]) / eps
    np.testing.assert_allclose(P1[0], np.outer(v, v), atol=1e-4 * np.abs(P).max())
    # past the bound: no turn
    if abs(beta) > 1e-3:
        assert clicked_axis_turn(x, shape, {"head": head, "tail": tail}, abs(beta) / 2) == 0.0


def test_a_track_from_clicks_takes_the_clicked_body_axis(flight_recording):
    """Clicks whose head-tail line is pitched 5 deg up from the model's: the track's body
    pitch is 5 deg up from the truth's, its outline still on the fly's; the true clicks
    leave the model's own axis."""
    from dataclasses import replace as dc_replace

    from flytrack.kinematics import pose_kinematics

    rec = load_recording(flight_recording)
    truth = read_pose_csv(flight_recording / "truth.csv")
    cfg = replace(TrackConfig(both_ways=False, fit_wings=False),
                  repair=replace(TrackConfig().repair, enabled=False))
    plain = track_recording(rec, frames=range(0, 8), prior=default_database(), config=cfg)
    assert abs(plain.shape.axis_pitch_deg) < 1.5
    lm = FlyModel(plain.shape).landmarks(truth[0])
    Rb = Rotation.from_quat(truth[0, 3:7])
    up5 = Rotation.from_rotvec([0.0, np.deg2rad(5.0), 0.0])
    head = lm["tail"] + Rb.apply(up5.apply(Rb.inv().apply(lm["head"] - lm["tail"])))
    pts = {k: v.copy() for k, v in rec.init_points.items()}
    for c, cam in enumerate(rec.cameras):
        if np.all(np.isfinite(pts["head"][c])):
            pts["head"][c] = cam.project(head[None])[0]
    tilted = track_recording(dc_replace(rec, init_points=pts), frames=range(0, 8),
                             prior=default_database(), config=cfg)
    assert tilted.shape.axis_pitch_deg == pytest.approx(plain.shape.axis_pitch_deg - 5.0,
                                                        abs=1.0)
    pitch = [pose_kinematics(s, rec.fps, up=rec.up)["body_pitch_deg"]
             for s in (tilted.state, truth[:8], plain.state)]
    assert np.median(pitch[0] - pitch[1]) == pytest.approx(5.0 + np.median(pitch[2] - pitch[1]),
                                                           abs=1.0)
    # the outline fits the same: the body where the truth's is
    a = FlyModel(tilted.shape).world_points(tilted.state)["body"]
    b = FlyModel(FlyShape()).world_points(truth[:8])["body"]
    assert np.median(np.linalg.norm(a - b, axis=-1)) < 0.05
    off = replace(cfg, click_axis_max_deg=None)
    model_axis = track_recording(dc_replace(rec, init_points=pts), frames=range(0, 8),
                                 prior=default_database(), config=off)
    assert model_axis.shape.axis_pitch_deg == 0.0


def test_keyframes_set_about_the_clicked_axis_are_kept_in_it(flight_recording):
    """A track in the clicked axis, corrected by a keyframe: tracked again in the model's
    own frame, the result is in the clicked axis again and the keyframe is kept as set."""
    from flytrack.keyframes import Keyframe, track_with_keyframes

    rec = load_recording(flight_recording)
    cfg = replace(TrackConfig(both_ways=False, fit_wings=False),
                  repair=replace(TrackConfig().repair, enabled=False))
    first = track_recording(rec, frames=range(0, 10), prior=default_database(), config=cfg)
    assert first.shape.axis_pitch_deg != 0.0
    key = Keyframe(6, first.state[6].copy(), ("body", "left_wing", "right_wing"))
    again = track_with_keyframes(rec, range(0, 10), {6: key}, prior=default_database(),
                                 config=cfg, shape=first.shape)
    assert again.shape.axis_pitch_deg == pytest.approx(first.shape.axis_pitch_deg)
    np.testing.assert_allclose(again.state[6], key.state, atol=1e-9)
    # the frames around it where the first track had them (its body, in the same frame)
    turn = [np.rad2deg((Rotation.from_quat(a[3:7]).inv() * Rotation.from_quat(b[3:7]))
                       .magnitude()) for a, b in zip(again.state, first.state, strict=True)]
    assert np.max(turn) < 2.0


def test_the_clicked_axis_is_measured_on_the_backward_pass_where_it_reached_the_frame(
        flight_recording, monkeypatch):
    """The clicked frame's body is taken as the backward pass found it (come from the
    frames after), not as the first pass's first fit."""
    import flytrack.track as T

    rec = load_recording(flight_recording)
    seen, real_both, real_turn = [], T._wings_both_ways, T.clicked_axis_turn

    def both(rec, result, prior, cfg, segs, progress=None, first=None, store=None):
        out = real_both(rec, result, prior, cfg, segs, progress, first, store=store)
        seen.append(dict(first))
        return out

    measured = []

    def turn(x, shape, clicked, max_deg):
        measured.append(np.array(x))
        return real_turn(x, shape, clicked, max_deg)

    monkeypatch.setattr(T, "_wings_both_ways", both)
    monkeypatch.setattr(T, "clicked_axis_turn", turn)
    cfg = replace(TrackConfig(fit_wings=False), repair=replace(TrackConfig().repair,
                                                               enabled=False))
    result = track_recording(rec, frames=range(0, 12), prior=default_database(), config=cfg)
    assert len(seen) == 1 and 0 in seen[0] and len(measured) == 1
    np.testing.assert_array_equal(measured[0], seen[0][0])
    assert result.shape.axis_pitch_deg == pytest.approx(
        -real_turn(seen[0][0], replace(result.shape, axis_pitch_deg=0.0), result.clicked, 15.0))


def test_in_two_views_a_rival_start_must_fit_clearly_better_than_the_prediction():
    from flytrack.track import _chosen_start

    costs = np.array([1.00, 0.97, 1.20])  # the held wings 3 % better than the prediction
    assert _chosen_start(costs, 3, 0.05) == 1  # three views: the lowest cost
    assert _chosen_start(costs, 2, 0.05) == 0  # two: not by enough
    assert _chosen_start(costs, 2, None) == 1
    assert _chosen_start(np.array([1.0, 0.90, 0.93]), 2, 0.05) == 1  # 10 % better: taken
    assert _chosen_start(np.array([np.inf, 2.0]), 2, 0.05) == 1  # no fit from the prediction
    assert _chosen_start(np.array([0.8, 1.0]), 2, 0.05) == 0


def test_a_run_the_backward_pass_fits_only_a_little_better_is_kept():
    """A run is taken from the backward pass only where that has at most half the track's
    flagged parts: where the fly leaves the views both are flagged, and one part fewer
    is no evidence."""
    from flytrack.track import _runs_from_back

    n = 12
    back_states, fwd_states = _rolled_off(n, (3, 4, 5, 6), 20.0)
    fwd_status, back_status = ["ok"] * n, ["ok"] * n
    for k in (3, 4, 6):
        fwd_status[k] = "poor_fit"
    for k in (3, 4):  # two of the track's three flagged frames
        back_status[k] = "poor_fit"
    ones, views = np.full(n, 1.0), np.full(n, 3)
    fwd = _fake_result(fwd_states, fwd_status, ones, views)
    assert _runs_from_back(fwd, _fake_result(back_states, back_status, ones, views),
                           TrackConfig(), 2.5) is fwd
    back_status[3] = "ok"  # one of three: taken
    out = _runs_from_back(fwd, _fake_result(back_states, back_status, ones, views),
                          TrackConfig(), 2.5)
    np.testing.assert_array_equal(out.state[3:7], back_states[3:7])
