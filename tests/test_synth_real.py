"""The generator as real recordings are: a given motion through a given rig, take-offs from
folded wings, wingbeats that are not sinusoids, and a fly that is not the tracker's model."""

from __future__ import annotations

import h5py
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from flytrack.calibration import read_any_calibration, write_any_calibration
from flytrack.io import POSE_COLUMNS, load_recording, write_table
from flytrack.kinematics import pose_kinematics, wing_angles, wing_vectors
from flytrack.model import LANDMARKS, FlyModel
from flytrack.render import render_rings
from flytrack.synth import (
    LABEL_BITS,
    SynthConfig,
    make_rig,
    make_trajectory,
    nominal_shape,
    stroke_frequency,
    synthesize,
)

from helpers import DATA
from helpers import run_cli as run

FPS = 6000.0


def _write_motion(path, poses, fps=FPS):
    n = len(poses)
    table = np.column_stack([np.arange(n), np.arange(n) / fps, poses])
    write_table(path, POSE_COLUMNS, {c: (table[:, i].astype(int) if i == 0 else table[:, i])
                                     for i, c in enumerate(POSE_COLUMNS)})


def _motion_at(target, n=30, seed=3, up=(0.0, 0.0, 1.0)):
    """A voluntary take-off of our own generator, moved to start at ``target``."""
    traj = make_trajectory("voluntary", n / FPS, np.random.default_rng(seed))
    poses = traj.poses(np.arange(n) / FPS)
    poses[:, :3] += np.asarray(target) - poses[0, :3]
    if np.allclose(up, (0.0, 0.0, -1.0)):  # the same flight in a z-down world
        flip = Rotation.from_euler("x", np.pi)
        poses[:, :3] = flip.apply(poses[:, :3])
        poses[:, 3:7] = (flip * Rotation.from_quat(poses[:, 3:7])).as_quat()
    return poses


def _distance_to(mask: np.ndarray, uv: np.ndarray) -> float:
    """Distance (px) from a sub-pixel position to the nearest pixel centre of a mask."""
    rows, cols = np.nonzero(mask)
    if not len(rows):
        return np.inf
    return float(np.min(np.hypot(cols - uv[0], rows - uv[1])))


@pytest.fixture(scope="module")
def dlt_rig(tmp_path_factory):
    """A DLT calibration in DLTdv's bottom-left pixels, 200 x 160 images, and a motion."""
    base = tmp_path_factory.mktemp("rig")
    cams = make_rig(np.random.default_rng(7), 3, 200, fly_px=60.0, target=(0, 0, 0))
    cams = [c.with_size(200, 160) for c in cams]
    write_any_calibration(base / "cal.csv", cams, "dlt", pixel_origin="bottom-left")
    poses = _motion_at((0.0, 0.0, 0.0), up=(0.0, 0.0, -1.0))
    _write_motion(base / "motion.csv", poses)
    return base, poses


def test_a_motion_through_a_dlt_rig_is_its_truth(dlt_rig, tmp_path, capsys):
    base, poses = dlt_rig
    out = tmp_path / "rec"
    code, msg, err = run(["synth", str(out), "--motion", str(base / "motion.csv"),
                          "--calibration", str(base / "cal.csv"), "--pixel-origin",
                          "bottom-left", "--size", "200x160", "--up", "0,0,-1",
                          "--body-length", "2.3", "--wing-length", "2.1", "--fly", "model",
                          "--no-blur", "--no-defocus", "--noise", "0"], capsys)
    assert code == 0, err
    assert "wrote 30 frames" in msg
    truth = np.genfromtxt(out / "truth.csv", delimiter=",", names=True)
    got = np.column_stack([truth[c] for c in POSE_COLUMNS[2:]])
    for s in (slice(0, 3),):
        assert np.abs(got[:, s] - poses[:, s]).max() < 1e-6
    for s in (slice(3, 7), slice(7, 11), slice(11, 15)):
        d = np.minimum(np.abs(got[:, s] - poses[:, s]).max(1),
                       np.abs(got[:, s] + poses[:, s]).max(1))
        assert d.max() < 1e-6
    kin = np.genfromtxt(out / "truth_kinematics.csv", delimiter=",", names=True)
    want = pose_kinematics(poses, FPS, up=(0.0, 0.0, -1.0))
    for c in ("body_roll_deg", "body_pitch_deg", "left_stroke_deg", "right_deviation_deg"):
        assert np.allclose(kin[c], want[c], atol=1e-6)
    rec = load_recording(out)
    assert np.allclose(rec.up, [0.0, 0.0, -1.0])
    assert rec.frames[0].shape == (160, 200) and rec.n_frames == 30
    # the model's landmarks land where the (bottom-left) calibration projects them
    cams = read_any_calibration(base / "cal.csv", sizes=[(200, 160)] * 3,
                                pixel_origin="bottom-left")
    shape = nominal_shape(2.3, 2.1)
    with h5py.File(out / "truth_masks.h5") as f:
        for k in (0, 15, 29):
            lm = FlyModel(shape).landmarks(poses[k])
            for cam in cams:
                lab = f[cam.name][k]
                body = (lab & LABEL_BITS["body"]) > 0
                wings = {s: (lab & LABEL_BITS[f"{s}_wing"]) > 0 for s in ("left", "right")}
                # (1.5 px: a pointed tip's last pixel may be less than half covered)
                for name in ("head", "tail"):
                    assert _distance_to(body, cam.project(lm[name])) <= 1.5, (k, cam.name, name)
                for s in ("left", "right"):
                    tip = cam.project(lm[f"{s}_tip"])
                    assert _distance_to(wings[s], tip) <= 1.5, (k, cam.name, s)
                    hinge = cam.project(lm[f"{s}_hinge"])
                    assert _distance_to(body | wings[s], hinge) <= 1.0
    # the clicks: every landmark in every view, about a pixel off
    assert set(rec.init_points) == set(LANDMARKS)
    assert all(np.isfinite(v[:, 0]).sum() >= 2 for v in rec.init_points.values())


def test_a_motion_through_a_real_rig_with_lens_distortion(tmp_path):
    """The real MultiCamSelfCal rig (656 x 491, radial distortion): a large 'fly' so that
    it covers pixels there; the recording carries the distortion in calibration.toml."""
    d = DATA / "flydra_sample_calibration"
    centre = np.loadtxt(d / "cam1.points4cal.dat")[:, :3].mean(axis=0)
    poses = _motion_at(centre, n=6)
    _write_motion(tmp_path / "m.csv", poses)
    cfg = SynthConfig(motion=str(tmp_path / "m.csv"), calibration=str(d), image_size=(656, 491),
                      body_length=40.0, wing_length=38.0, fly="model", motion_blur=False,
                      defocus=False, noise=0.0)
    rec_dir = synthesize(tmp_path / "rec", cfg)
    assert (rec_dir / "calibration.toml").exists()
    rec = load_recording(rec_dir)
    assert all(c.has_distortion for c in rec.cameras)
    lm = FlyModel(nominal_shape(40.0, 38.0)).landmarks(poses[3])
    with h5py.File(rec_dir / "truth_masks.h5") as f:
        for cam in rec.cameras:
            body = (f[cam.name][3] & LABEL_BITS["body"]) > 0
            assert body.sum() > 100
            for name in ("head", "tail"):
                assert _distance_to(body, cam.project(lm[name])) <= 1.5


@pytest.mark.parametrize(("rows", "msg"), [
    ("drop", "missing column 'qrw_w'"),
    ("norm", "line 3: expected unit quaternions, got qb of norm 0.8"),
    ("nan", "line 4: expected finite numbers, got x = nan"),
])
def test_bad_motion_tables_are_one_line_errors(dlt_rig, tmp_path, capsys, rows, msg):
    base, poses = dlt_rig
    path = tmp_path / "m.csv"
    bad = poses[:5].copy()
    if rows == "norm":
        bad[1, 3:7] *= 0.8
    if rows == "nan":
        bad[2, 0] = np.nan
    _write_motion(path, bad)
    if rows == "drop":
        lines = path.read_text().splitlines()
        path.write_text("\n".join(",".join(r.split(",")[:-1]) for r in lines) + "\n")
    code, _, err = run(["synth", str(tmp_path / "r"), "--motion", str(path), "--calibration",
                        str(base / "cal.csv"), "--size", "200x160"], capsys)
    assert code == 2 and err.count("\n") == 1
    assert str(path) in err and msg in err
    assert not (tmp_path / "r").exists()


def test_motion_and_calibration_go_together(dlt_rig, tmp_path, capsys):
    base, _ = dlt_rig
    code, _, err = run(["synth", str(tmp_path / "r"), "--motion", str(base / "motion.csv")],
                       capsys)
    assert code == 2 and "--motion and --calibration" in err
    code, _, err = run(["synth", str(tmp_path / "r"), "--motion", str(base / "motion.csv"),
                        "--calibration", str(base / "cal.csv")], capsys)
    assert code == 2 and "--size WxH" in err


@pytest.mark.parametrize("seed", range(6))
def test_takeoff_starts_folded_and_raises_each_wing_in_its_own_time(seed):
    traj = make_trajectory("takeoff", 0.05, np.random.default_rng(seed))
    p = traj.params
    t_raise = {s: p[s]["t_raise"] for s in ("left_wing", "right_wing")}
    # one wing raised 1-6 ms before the other, each over 10-20 ms
    assert 1e-3 <= abs(t_raise["left_wing"] - t_raise["right_wing"]) <= 6e-3
    for s in t_raise:
        assert 0.010 <= p[s]["raise_time"] <= 0.020
    pose0 = traj.poses(0.0)
    for s, sl in (("left_wing", slice(7, 11)), ("right_wing", slice(11, 15))):
        u, _ = wing_vectors(pose0[sl], s)
        assert u[0] < -0.85  # folded: the span points back along the body
        # still folded just before its raising starts, then raised before the downstroke
        before = traj.poses(t_raise[s] - 1e-4)
        assert wing_vectors(before[sl], s)[0][0] < -0.85
        done = t_raise[s] + p[s]["raise_time"]
        assert done < p["t_flap"]
        up = traj.poses(done)
        theta = wing_angles(up[sl], s)[0]
        assert np.rad2deg(theta) < -40  # at the dorsal reversal, ready for the downstroke
    # and the first downstroke follows: the stroke moves forward after t_flap
    t = p["t_flap"] + np.array([0.0, 1.0]) / stroke_frequency(traj, p["t_flap"]) * 0.4
    th = wing_angles(traj.poses(t)[:, 7:11], "left_wing")[:, 0]
    assert th[1] > th[0] + np.deg2rad(40)


def test_raising_times_differ_between_seeds():
    first = {round(make_trajectory("takeoff", 0.05, np.random.default_rng(s)).params[
        "left_wing"]["t_raise"], 6) for s in range(8)}
    assert len(first) == 8


def test_wingbeats_are_not_sinusoids():
    shapes, sharp, freqs, asym = set(), [], [], []
    for seed in range(40):
        traj = make_trajectory(["voluntary", "escape", "takeoff"][seed % 3], 0.05,
                               np.random.default_rng(seed))
        w = traj.params["left_wing"]
        shapes.add(w["deviation_shape"])
        freqs.append(traj.params["freq_end"])
        asym.append(abs(w["amplitude"] - traj.params["right_wing"]["amplitude"]))
        # the wing's rotation: most of the flip within a sixth of the wingbeat
        f = stroke_frequency(traj, traj.params["t_flap"] + 0.02)
        t = traj.params["t_flap"] + 0.02 + np.linspace(0.0, 1.0 / f, 200)
        psi = np.unwrap(wing_angles(traj.poses(t)[:, 7:11], "left_wing")[:, 2])
        rate = np.abs(np.diff(psi))
        sharp.append(np.sort(rate)[-33:].sum() / rate.sum())
    assert shapes == {"U", "oval", "eight"}
    assert min(freqs) > 199 and max(freqs) < 301 and max(freqs) - min(freqs) > 40
    assert np.median(sharp) > 0.6  # a sinusoidal rotation would give about 0.33
    assert np.rad2deg(max(asym)) > 8


def _model_iou(rec_dir, k, shape):
    rec = load_recording(rec_dir)
    truth = np.genfromtxt(rec_dir / "truth.csv", delimiter=",", names=True)
    pose = np.array([truth[c][k] for c in POSE_COLUMNS[2:]])
    model = FlyModel(shape)
    out = []
    with h5py.File(rec_dir / "truth_masks.h5") as f:
        for cam in rec.cameras:
            lab = f[cam.name][k]
            fly = (lab & (LABEL_BITS["body"] | LABEL_BITS["left_wing"]
                          | LABEL_BITS["right_wing"])) > 0
            drawn = np.zeros(lab.shape, np.uint8)
            for part in ("body", "head", "left_wing", "right_wing"):
                render_rings(model.world_rings(pose, part), cam, drawn,
                             closed_outline=part.endswith("wing"), supersample=4)
            m = drawn >= 128
            out.append((m & fly).sum() / (m | fly).sum())
    return np.array(out)


def test_the_default_fly_is_not_the_model(tmp_path):
    from flytrack.synth._recording import nominal_shape as _ns

    unlike = synthesize(tmp_path / "u", SynthConfig(frames=8, size=256, fly_px=80.0, seed=3,
                                                    motion_blur=False))
    model = synthesize(tmp_path / "m", SynthConfig(frames=8, size=256, fly_px=80.0, seed=3,
                                                   motion_blur=False, fly="model"))
    shape = _ns(None, None)
    for k in (0, 7):
        iou_u = _model_iou(unlike, k, shape)
        iou_m = _model_iou(model, k, shape)
        assert iou_m.min() > 0.97  # --fly model draws exactly the tracker's model
        assert iou_u.min() < 0.95  # the unlike fly differs in some view
    # both recordings have the same motion (the fly is drawn from its own random stream)
    assert (unlike / "truth.csv").read_text() == (model / "truth.csv").read_text()


def test_unlike_flies_differ_between_seeds(tmp_path):
    import json

    params = []
    for seed in (1, 2):
        rec = synthesize(tmp_path / f"r{seed}", SynthConfig(frames=1, size=64, fly_px=25.0,
                                                            seed=seed, masks=False))
        params.append(json.loads((rec / "synth.json").read_text())["fly"])
    assert params[0]["kind"] == "unlike"
    assert params[0]["body_length_mm"] != params[1]["body_length_mm"]
    assert params[0]["tip_roundness"] != params[1]["tip_roundness"]
    for p in params:  # a few per cent off the nominal lengths the clicks give
        assert 0.95 < p["body_length_mm"] / p["nominal_body_length_mm"] < 1.05
        assert 0.95 < p["wing_length_mm"] / p["nominal_wing_length_mm"] < 1.05


def test_init_points_are_the_nominal_landmarks(dlt_rig, tmp_path):
    base, poses = dlt_rig
    rec_dir = synthesize(tmp_path / "r", SynthConfig(
        motion=str(base / "motion.csv"), calibration=str(base / "cal.csv"),
        pixel_origin="bottom-left", image_size=(200, 160), up=(0.0, 0.0, -1.0),
        frame_range=(2, 9), masks=False))
    rec = load_recording(rec_dir)
    assert rec.n_frames == 7
    lm = FlyModel(nominal_shape(None, None)).landmarks(poses[2])
    seen = 0
    for name in LANDMARKS:
        for i, cam in enumerate(rec.cameras):
            uv = cam.project(lm[name])
            if cam.in_image(uv, margin=4.0):
                assert np.linalg.norm(rec.init_points[name][i] - uv) < 3.5
                seen += 1
            elif not cam.in_image(uv, margin=-4.0):
                assert np.all(np.isnan(rec.init_points[name][i]))  # not clicked where unseen
    assert seen >= 12
    no_clicks = synthesize(tmp_path / "n", SynthConfig(
        motion=str(base / "motion.csv"), calibration=str(base / "cal.csv"),
        pixel_origin="bottom-left", image_size=(200, 160), frame_range=(0, 2), masks=False,
        init_points=False))
    assert not (no_clicks / "init_points.csv").exists()
    assert load_recording(no_clicks).init_points is None
